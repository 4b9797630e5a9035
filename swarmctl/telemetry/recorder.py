"""The flight recorder: a .tlog of every MAVLink frame, and the per-tick trace (.npz).

Owns two writers and the names of a flight's log files.

* :class:`TlogWriter` is a link tap (``network.taps.append(writer)``): each frame
  in or out is written as the format QGroundControl, MAVProxy and pymavlink's
  ``mavlogdump.py`` read: an 8-byte big-endian count of microseconds since the
  Unix epoch, then the raw MAVLink frame. Writes are buffered so the control
  loop never waits for the disk. A write error (a full disk) never reaches the
  network: the first one is logged, kept in ``error`` and ends the recording.
* :class:`TraceRecorder` is a control-loop tick hook (``loop.tick_hooks.append(rec)``):
  it streams each tick's positions, velocities, active flags, target and the
  flocking law's per-rule weights and vectors to a :class:`swarmctl.trace.Trace`
  file in chunks (a writer thread; memory bounded however long the flight), which
  ``swarmctl plot`` reads like an experiment's. A write error (a full disk) stops
  that recording with one warning line, never the flight.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import queue
import re
import shutil
import struct
import tempfile
import threading
import weakref
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Protocol

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import UserError
from swarmctl.flocking import RULES
from swarmctl.mission.schema import LogSpec
from swarmctl.trace import STREAMED_FORMAT_VERSION, Trace, tick_dtype

__all__ = ["FlightLogPaths", "TickLike", "TlogWriter", "TraceRecorder", "flight_log_paths"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_STAMP = struct.Struct(">Q")


# --- file names ------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightLogPaths:
    tlog: Path
    trace: Path
    summary: Path


def flight_log_paths(spec: LogSpec, mission_name: str,
                     started: datetime | None = None) -> FlightLogPaths:
    """``<directory>/<mission>-<UTC yyyymmdd-hhmmss>.{tlog,trace.npz,summary.json}``."""
    when = (started or datetime.now(UTC)).astimezone(UTC).strftime("%Y%m%d-%H%M%S")
    stem = f"{re.sub(r'[^A-Za-z0-9_.-]+', '-', mission_name).strip('-') or 'flight'}-{when}"
    d = spec.directory
    return FlightLogPaths(d / f"{stem}.tlog", d / f"{stem}.trace.npz", d / f"{stem}.summary.json")


def _reason(err: BaseException) -> str:
    """An OS error as its message ("No space left on device"), anything else with its type."""
    if isinstance(err, OSError):
        return err.strerror or str(err)
    return f"{type(err).__name__}: {err}"


def _create(path: Path, what: str) -> BinaryIO:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("wb", buffering=1 << 20)
    except OSError as err:
        raise UserError(f"{path}: cannot create the {what}: {err.strerror or err}") from None


# --- tlog ----------------------------------------------------------------------------------------


class TlogWriter:
    """A link tap writing every frame to a .tlog; call ``close()`` (or use ``with``).

    After the first write error (``failed``; one warning line, "recording stopped: disk
    full writing <path>", and ``error`` says which file and why, for the summary) the
    writer drops every further frame: the frames counted in ``frames`` before it are in
    the file, up to the last flush.
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 1.0) -> None:
        self.path = Path(path)
        self._file: BinaryIO | None = _create(self.path, "tlog")
        self._flush_interval_s = flush_interval_s
        self._last_flush_s = 0.0
        self.frames = 0
        self.bytes = 0
        self.failed = False
        self.error: str | None = None

    def __call__(self, direction: str, frame: bytes, wall_time_s: float) -> None:
        """The :data:`swarmctl.link.network.Tap` signature; direction is not stored in a tlog."""
        self.write(frame, wall_time_s)

    def write(self, frame: bytes, wall_time_s: float) -> None:
        if self._file is None or not frame:
            return
        try:
            self._file.write(_STAMP.pack(round(wall_time_s * 1e6)))
            self._file.write(frame)
            if wall_time_s - self._last_flush_s >= self._flush_interval_s:
                # a crash loses at most about one interval of traffic
                self._file.flush()
                self._last_flush_s = wall_time_s
        except Exception as err:  # a tap must never raise into the network
            # a full disk must not take the flight down: stop logging, say so once
            why = _reason(err)
            full = isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)
            log.warning("recording stopped: %s writing %s (%d frames recorded; the flight goes on)",
                        "disk full" if full else why, self.path, self.frames)
            self.failed = True  # the session reports ``error`` with the flight's other log errors
            self.error = (f"{self.path}: cannot write the tlog: {why}; recording stopped after "
                          f"{self.frames} frames (the flight goes on)")
            self._close_quietly()
            return
        self.frames += 1
        self.bytes += len(frame) + _STAMP.size

    def close(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            try:
                f.close()  # the last flush: where a full disk shows at the end of a flight
            except OSError as err:
                self._fail(f"{_reason(err)} (last flush); the end of the recording is missing")

    def _fail(self, why: str) -> None:
        self.failed = True
        self.error = f"{self.path}: cannot write the tlog: {why}"
        log.error("%s", self.error)

    def _close_quietly(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


# --- per-tick trace ------------------------------------------------------------------------------


class _OutputLike(Protocol):
    @property
    def weights(self) -> dict[str, FloatArray]: ...
    @property
    def vectors(self) -> dict[str, FloatArray]: ...


class TickLike(Protocol):
    """What the recorder reads from a tick (swarmctl.control.TickRecord satisfies it)."""

    @property
    def time_s(self) -> float: ...
    @property
    def position_ned_m(self) -> FloatArray: ...
    @property
    def velocity_ned_m_s(self) -> FloatArray: ...
    @property
    def active(self) -> NDArray[np.bool_]: ...
    @property
    def output(self) -> _OutputLike | None: ...
    @property
    def target_ne_m(self) -> FloatArray | None: ...


class TraceRecorder:
    """Streams ticks to a trace file as they come; ``save(path)`` / ``trace()`` end the recording.

    Ticks without a law output (hold, takeoff) record zero weights and vectors.
    Vectors of the horizontal (2-D) law are padded to the positions' 3 axes, and
    the target's down coordinate is ``-altitude_m`` so every target row is finite.

    Memory is bounded whatever the flight's length: each tick is copied into a
    chunk of records (:func:`swarmctl.trace.tick_dtype`, ``chunk_bytes`` each, at
    most ``buffers`` chunks in memory) and a full chunk goes to a writer thread that
    compresses it into the file (:data:`swarmctl.trace.STREAMED_FORMAT_VERSION`), so
    neither the disk nor zlib ever holds up the control loop. ``path``: the file
    (created with the first tick); without one, a temporary file that ``save``
    copies; either way, ``close()`` (or ``save``) ends it. If no chunk is free when
    a tick comes (the writer behind: a stalled disk), the tick is dropped and counted
    (``dropped``) unless ``drop_when_behind`` is false (then it waits for the writer:
    for tests and tools, not for flight).

    A write error (a full disk) never reaches the control loop: the recording stops,
    one warning line says so ("recording stopped: disk full writing <path>"), ticks
    are ignored from then on, ``failed`` is set and ``error`` is the line for the
    summary; ``save`` raises :class:`UserError` with it.
    """

    def __init__(
        self,
        vehicle_ids: tuple[str, ...] | list[str],
        *,
        path: str | Path | None = None,
        obstacle_points_ne_m: FloatArray | None = None,
        altitude_m: float = 0.0,
        chunk_bytes: int = 1 << 20,
        buffers: int = 3,
        compresslevel: int = 1,
        drop_when_behind: bool = True,
    ) -> None:
        if buffers < 2:
            raise ValueError(f"buffers must be >= 2 (one filling, one writing), got {buffers}")
        self.vehicle_ids = tuple(vehicle_ids)
        self.n = len(self.vehicle_ids)
        self.obstacle_points = (np.zeros((0, 2)) if obstacle_points_ne_m is None
                                else np.asarray(obstacle_points_ne_m, dtype=np.float64)[:, :2])
        self.target_down_m = -float(altitude_m)
        self.path = Path(path) if path is not None else None
        self.chunk_bytes = chunk_bytes
        self.max_buffers = buffers
        self.compresslevel = compresslevel
        self.drop_when_behind = drop_when_behind
        self.ticks = 0          # recorded: in the file, or on their way to it
        self.dropped = 0        # not recorded: the writer was behind
        self.written = 0        # in the file (the writer thread's count)
        self.failed = False
        self.error: str | None = None
        self.closed = False
        self._file: Path | None = self.path  # where the writer writes (a temporary file if no path)
        self._temp: Any = None               # weakref.finalize removing the temporary file
        self._dtype: np.dtype[np.void] | None = None
        self._d = 3
        self.chunk_ticks = 0
        self._allocated = 0
        self._chunk: _Chunk | None = None
        self._k = 0
        self._free: queue.SimpleQueue[_Chunk] = queue.SimpleQueue()
        self._todo: queue.SimpleQueue[tuple[_Chunk, int] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._weight_names = tuple(f"weight_{r}" for r in RULES)
        self._vector_names = tuple(f"vector_{r}" for r in RULES)

    def __call__(self, record: TickLike) -> None:
        self.on_tick(record)

    def __len__(self) -> int:
        return self.ticks

    @property
    def memory_bytes(self) -> int:
        """The bytes of tick records held in memory (the chunks allocated): bounded."""
        return self._allocated * self.chunk_ticks * (self._dtype.itemsize if self._dtype else 0)

    # --- the control loop's side: never blocks on the disk -------------------------------------

    def on_tick(self, record: TickLike) -> None:
        if self.closed or self.failed:
            return
        n = self.n
        pos = np.asarray(record.position_ned_m, dtype=np.float64).reshape(n, -1)
        if self._dtype is None:
            self._start(pos.shape[1])
        d = self._d
        chunk = self._chunk
        if chunk is None:
            chunk = self._chunk = self._take_chunk()
            if chunk is None:
                if self.failed:
                    return
                self.dropped += 1
                if self.dropped == 1:
                    log.warning("%s: the disk is behind; dropping trace ticks until it catches up",
                                self._file)
                return
        v, k = chunk.views, self._k
        v["time_s"][k] = record.time_s
        v["position"][k] = pos
        v["velocity"][k] = np.asarray(record.velocity_ned_m_s, dtype=np.float64).reshape(n, d)
        v["active"][k] = np.asarray(record.active, dtype=bool).reshape(n)
        target = v["target"][k]
        target[:] = np.nan
        if record.target_ne_m is not None:
            t = np.asarray(record.target_ne_m, dtype=np.float64)
            m = min(d, t.shape[0])
            target[:m] = t[:m]
            if d == 3 and t.shape[0] == 2:
                target[2] = self.target_down_m
        out = record.output
        for r, wname, vname in zip(RULES, self._weight_names, self._vector_names, strict=True):
            if out is None:
                v[wname][k] = 0.0
                v[vname][k] = 0.0
                continue
            v[wname][k] = np.asarray(out.weights[r], dtype=np.float64).reshape(n)
            vec = np.asarray(out.vectors[r], dtype=np.float64).reshape(n, -1)
            row = v[vname][k]
            m = min(d, vec.shape[1])
            row[:, :m] = vec[:, :m]
            if m < d:
                row[:, m:] = 0.0
        self.ticks += 1
        self._k = k + 1
        if self._k == self.chunk_ticks:
            self._todo.put((chunk, self._k))
            self._chunk, self._k = None, 0

    def _start(self, d: int) -> None:
        self._d = d
        self._dtype = tick_dtype(self.n, d)
        self.chunk_ticks = max(1, self.chunk_bytes // self._dtype.itemsize)
        if self._file is None:
            fd, name = tempfile.mkstemp(prefix="swarmctl-", suffix=".trace.npz")
            os.close(fd)
            self._file = Path(name)
            self._temp = weakref.finalize(self, _unlink_quietly, self._file)
        self._thread = threading.Thread(target=self._write_all, name=f"trace {self._file.name}",
                                        daemon=True)
        self._thread.start()

    def _take_chunk(self) -> _Chunk | None:
        with contextlib.suppress(queue.Empty):
            return self._free.get_nowait()
        if self._allocated < self.max_buffers:
            assert self._dtype is not None
            self._allocated += 1
            records = np.empty(self.chunk_ticks, dtype=self._dtype)
            records.view(np.uint8)[:] = 0  # every page now, not lazily as ticks fill it
            return _Chunk(records)
        while not self.drop_when_behind:  # wait for the writer, unless it has stopped
            with contextlib.suppress(queue.Empty):
                return self._free.get(timeout=0.05)
            if self.failed or self._thread is None or not self._thread.is_alive():
                break
        return None

    # --- the writer thread -------------------------------------------------------------------------

    def _write_all(self) -> None:
        assert self._file is not None and self._dtype is not None
        fh: BinaryIO | None = None
        first: Exception | None = None  # the error that stopped it (not those of the cleanup)
        try:
            fh = _open_for_writing(self._file)
            zf = zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED,
                                 compresslevel=self.compresslevel)
            with zf:
                with zf.open("ticks", "w", force_zip64=True) as member:
                    while (item := self._todo.get()) is not None:
                        chunk, k = item
                        try:
                            member.write(chunk.records[:k].view(np.uint8).data)
                            fh.flush()  # a full disk shows here, for this chunk
                        except Exception as err:
                            first = err
                            raise
                        self.written += k
                        self._free.put(chunk)
                meta: dict[str, NDArray[Any]] = {
                    "format_version": np.array(STREAMED_FORMAT_VERSION),
                    "tick_dtype": np.zeros(0, dtype=self._dtype),
                    "tick_count": np.array(self.written),
                    "obstacle_points": self.obstacle_points,
                    "vehicle_ids": np.array(self.vehicle_ids, dtype=str),
                    "units": np.array("m"),
                }
                for name, array in meta.items():
                    with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                        np.lib.format.write_array(f, array, allow_pickle=False)
            fh.close()  # the last flush
        except Exception as err:
            self._writer_failed(first or err)
            if fh is not None:
                with contextlib.suppress(Exception):
                    fh.close()

    def _writer_failed(self, err: Exception) -> None:
        why = _reason(err)
        if self._closing:  # the end of the recording: save() raises it, the session logs it
            self.error = f"{self._file}: cannot write the trace: {why}"
        else:
            full = isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)
            log.warning("recording stopped: %s writing %s (%d ticks recorded; the flight goes on)",
                        "disk full" if full else why, self._file, self.written)
            self.error = (f"{self._file}: cannot write the trace: {why}; recording stopped after "
                          f"{self.written} ticks (the flight went on); the file is incomplete")
        self.failed = True

    # --- the end --------------------------------------------------------------------------------

    def close(self) -> None:
        """End the recording: the last chunk and the file's directory are written (waits for them)."""
        if self.closed:
            return
        self.closed = True
        if self._thread is None:
            return
        self._closing = True
        if self._chunk is not None and self._k and not self.failed:
            self._todo.put((self._chunk, self._k))
        self._chunk, self._k = None, 0
        self._todo.put(None)
        self._thread.join()

    def trace(self) -> Trace:
        """The whole recording, read back (ends it): for tests and tools, not for long flights."""
        self.close()
        if self.error is not None:
            raise UserError(self.error)
        if self._file is None or not self.written:
            return self._empty()
        return Trace.load(self._file)

    def _empty(self) -> Trace:
        d, n = self._d, self.n
        return Trace(
            time_s=np.zeros(0), position=np.zeros((0, n, d)), velocity=np.zeros((0, n, d)),
            active=np.zeros((0, n), dtype=bool),
            weights={r: np.zeros((0, n)) for r in RULES},
            vectors={r: np.zeros((0, n, d)) for r in RULES},
            target=np.zeros((0, d)), obstacle_points=self.obstacle_points,
            vehicle_ids=self.vehicle_ids, units="m",
        )

    def save(self, path: str | Path) -> Path:
        """End the recording and have it at ``path`` (the file itself when it was recorded there)."""
        p = Path(path)
        self.close()
        if self.error is not None:
            raise UserError(self.error)
        try:
            if self._file is None or not self.written:
                p.parent.mkdir(parents=True, exist_ok=True)
                return self._empty().save(p)
            if not (p.exists() and p.samefile(self._file)):
                p.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(self._file, p)
        except OSError as err:
            raise UserError(f"{p}: cannot write the trace: {err.strerror or err}") from None
        return p


class _Chunk:
    """A chunk of tick records and a view per field (made once, not per tick)."""

    def __init__(self, records: NDArray[np.void]) -> None:
        self.records = records
        names = records.dtype.names or ()
        self.views: dict[str, NDArray[Any]] = {name: records[name] for name in names}


def _open_for_writing(path: Path) -> BinaryIO:
    """The trace file, opened by the writer thread (a seam for tests)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.open("wb", buffering=1 << 16)


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()
