"""The flight recorder: a .tlog of every MAVLink frame, and the per-tick trace (.npz).

Owns two writers and the names of a flight's log files.

* :class:`TlogWriter` is a link tap (``network.taps.append(writer)``): each frame
  in or out is written as the format QGroundControl, MAVProxy and pymavlink's
  ``mavlogdump.py`` read: an 8-byte big-endian count of microseconds since the
  Unix epoch, then the raw MAVLink frame. Writes are buffered so the control
  loop never waits for the disk. A write error (a full disk) never reaches the
  network: the first one is logged, kept in ``error`` and ends the recording.
* :class:`TraceRecorder` is a control-loop tick hook (``loop.tick_hooks.append(rec)``):
  it accumulates each tick's positions, velocities, active flags, target and the
  flocking law's per-rule weights and vectors, and saves a
  :class:`swarmctl.trace.Trace`, which ``swarmctl plot`` reads like an experiment's.
"""

from __future__ import annotations

import contextlib
import logging
import re
import struct
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Protocol

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import UserError
from swarmctl.flocking import RULES
from swarmctl.mission.schema import LogSpec
from swarmctl.trace import Trace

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

    After the first write error (``failed``; ``error`` says which file and why, as
    logged once) the writer drops every further frame: the frames counted in
    ``frames`` before it are in the file, up to the last flush.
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
            self._fail(f"{_reason(err)}; recording stopped after {self.frames} frames "
                       "(the flight goes on)")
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
    """Accumulates ticks; ``trace()`` / ``save(path)`` build the :class:`Trace`.

    Ticks without a law output (hold, takeoff) record zero weights and vectors.
    Vectors of the horizontal (2-D) law are padded to the positions' 3 axes, and
    the target's down coordinate is ``-altitude_m`` so every target row is finite.
    ``max_ticks`` bounds memory on long flights: the oldest half is thinned away.
    """

    def __init__(
        self,
        vehicle_ids: tuple[str, ...] | list[str],
        *,
        obstacle_points_ne_m: FloatArray | None = None,
        altitude_m: float = 0.0,
        max_ticks: int = 200_000,
    ) -> None:
        self.vehicle_ids = tuple(vehicle_ids)
        self.n = len(self.vehicle_ids)
        self.obstacle_points = (np.zeros((0, 2)) if obstacle_points_ne_m is None
                                else np.asarray(obstacle_points_ne_m, dtype=np.float64)[:, :2])
        self.target_down_m = -float(altitude_m)
        self.max_ticks = max_ticks
        self._time: list[float] = []
        self._pos: list[FloatArray] = []
        self._vel: list[FloatArray] = []
        self._active: list[NDArray[np.bool_]] = []
        self._target: list[FloatArray] = []
        self._weights: dict[str, list[FloatArray]] = {r: [] for r in RULES}
        self._vectors: dict[str, list[FloatArray]] = {r: [] for r in RULES}

    def __call__(self, record: TickLike) -> None:
        self.on_tick(record)

    def __len__(self) -> int:
        return len(self._time)

    def on_tick(self, record: TickLike) -> None:
        pos = np.array(record.position_ned_m, dtype=np.float64).reshape(self.n, -1)
        d = pos.shape[1]
        self._time.append(float(record.time_s))
        self._pos.append(pos)
        self._vel.append(np.array(record.velocity_ned_m_s, dtype=np.float64).reshape(self.n, d))
        self._active.append(np.array(record.active, dtype=bool).reshape(self.n))
        target = np.full(d, np.nan)
        if record.target_ne_m is not None:
            t = np.asarray(record.target_ne_m, dtype=np.float64)
            target[: min(d, t.shape[0])] = t[:d]
            if d == 3 and t.shape[0] == 2:
                target[2] = self.target_down_m
        self._target.append(target)
        out = record.output
        for r in RULES:
            if out is None:
                self._weights[r].append(np.zeros(self.n))
                self._vectors[r].append(np.zeros((self.n, d)))
                continue
            self._weights[r].append(np.array(out.weights[r], dtype=np.float64).reshape(self.n))
            vec = np.array(out.vectors[r], dtype=np.float64).reshape(self.n, -1)
            padded = np.zeros((self.n, d))
            padded[:, : min(d, vec.shape[1])] = vec[:, :d]
            self._vectors[r].append(padded)
        if len(self._time) > self.max_ticks:
            self._thin()

    def _thin(self) -> None:
        # keep every other tick of the older half: long flights lose resolution, not their start
        half = len(self._time) // 2
        keep = list(range(0, half, 2)) + list(range(half, len(self._time)))

        def pick(xs: list[FloatArray]) -> list[FloatArray]:
            return [xs[i] for i in keep]

        self._time = [self._time[i] for i in keep]
        self._pos, self._vel, self._target = pick(self._pos), pick(self._vel), pick(self._target)
        self._active = [self._active[i] for i in keep]
        for r in RULES:
            self._weights[r] = pick(self._weights[r])
            self._vectors[r] = pick(self._vectors[r])

    def trace(self) -> Trace:
        d = self._pos[0].shape[1] if self._pos else 3
        t = len(self._time)

        def stack(xs: list[FloatArray], shape: tuple[int, ...]) -> FloatArray:
            return np.stack(xs) if xs else np.zeros(shape)

        return Trace(
            time_s=np.array(self._time, dtype=np.float64),
            position=stack(self._pos, (0, self.n, d)),
            velocity=stack(self._vel, (0, self.n, d)),
            active=(np.stack(self._active) if self._active
                    else np.zeros((0, self.n), dtype=bool)),
            weights={r: stack(self._weights[r], (t, self.n)) for r in RULES},
            vectors={r: stack(self._vectors[r], (t, self.n, d)) for r in RULES},
            target=stack(self._target, (0, d)),
            obstacle_points=self.obstacle_points,
            vehicle_ids=self.vehicle_ids,
            units="m",
        )

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            return self.trace().save(p)
        except OSError as err:
            raise UserError(f"{p}: cannot write the trace: {err.strerror or err}") from None
