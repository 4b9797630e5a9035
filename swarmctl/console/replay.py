"""A recorded flight (or an experiment trace) as the console's replay: ``hello`` and ``/api/replay``.

:func:`load_replay` takes any of a flight's three log files (``<mission>-<yyyymmdd-hhmmss>``
``.trace.npz``, ``.tlog`` or ``.summary.json``, see
:func:`swarmctl.telemetry.recorder.flight_log_paths`) and finds the other two beside it,
or an experiment's ``--trace-episode`` trace alone. It returns the ``hello`` message
and the ``GET /api/replay`` body of docs/console.md:

- from the trace: times, north/east positions, altitudes (``-down`` of a 3-D flight
  recording; null for 2-D traces and experiment traces), active flags, the target, the
  obstacle points, the vehicle ids and units; decimated evenly to at most
  :data:`MAX_FRAMES` frames (the last one kept) and rounded to centimetres, NaN as null;
- from the tlog: each vehicle's ``phase`` over time (``"armed OFFBOARD"``,
  ``"disarmed AUTO.LOITER"``, null before its first heartbeat) and an ``info`` event per
  arm, disarm and mode change. Heartbeats are matched to vehicles by the summary's
  system ids (without a summary there is no reliable mapping: phase null). The tlog's
  wall-clock stamps are put on the trace's clock by the controller's own TIMESYNC
  requests in it (``ts1`` is the controller clock, the clock of the trace);
- from the summary: the mission name, ``warning`` events for crashes and losses (when
  they happened), vehicle notes and log errors, and ``info`` events for its notes (these
  at the end).

Memory stays bounded whatever the flight's length: a streamed trace is read in pieces
and only the kept frames' positions, flags and targets are copied out (never the
per-rule weights and vectors); the tlog is scanned frame by frame without decoding
anything but HEARTBEAT and TIMESYNC, keeping only the changes of state.
"""

from __future__ import annotations

import json
import mmap
import re
import struct
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import UserError, one_line
from swarmctl.files import RESULTS_LIMIT, TRACE_LIMIT, check_regular_file, parse_json, read_text_bounded
from swarmctl.trace import STREAMED_FORMAT_VERSION

__all__ = ["MAX_FRAMES", "Replay", "flight_files", "load_replay"]

MAX_FRAMES = 6000
_READ_BYTES = 1 << 22            # a streamed trace is read in pieces of about this size
_TRACE_SUFFIX = ".trace.npz"
_TLOG_SUFFIX = ".tlog"
_SUMMARY_SUFFIX = ".summary.json"
_STAMPED = re.compile(r"^(?P<mission>.+)-\d{8}-\d{6}$")
_FIELDS = ("time_s", "position", "active", "target")

# MAVLink framing (the tlog: an 8-byte big-endian microsecond stamp, then one frame)
_STAMP = struct.Struct(">Q")
_V2, _V1 = 0xFD, 0xFE
_SIGNED = 0x01
_HEARTBEAT_ID, _HEARTBEAT_CRC_EXTRA = 0, 50
_TIMESYNC_ID, _TIMESYNC_CRC_EXTRA = 111, 34
_HEARTBEAT = struct.Struct("<IBBBBB")   # custom_mode, type, autopilot, base_mode, system_status, version
_TIMESYNC = struct.Struct("<qq")        # tc1, ts1 (ns)
_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_SAFETY_ARMED = 128
_MAX_TLOG_GAP_S = 7 * 86400.0           # a stamp this far from the first one is not a stamp


@dataclass(frozen=True)
class Replay:
    """``hello``: the console's hello message (mode ``replay``); ``data``: the /api/replay body."""

    hello: dict[str, Any]
    data: dict[str, Any]


@dataclass(frozen=True)
class FlightFiles:
    trace: Path
    tlog: Path | None
    summary: Path | None


def load_replay(path: str | Path) -> Replay:
    """The replay of the flight (or experiment trace) at ``path``; UserError naming a bad file."""
    files = flight_files(Path(path))
    summary = _read_summary(files.summary) if files.summary is not None else None
    frames = _read_frames(files.trace)
    n = len(frames.vehicle_ids)
    time_s = frames.time_s
    duration_s = float(time_s[-1] - time_s[0]) if time_s.size else 0.0
    end_s = float(time_s[-1]) if time_s.size else 0.0

    phase: list[list[str | None]] | None = None
    events: list[dict[str, Any]] = []
    sysids = _system_ids(summary, frames.vehicle_ids) if summary is not None else None
    if files.tlog is not None and sysids:
        states = _read_tlog(files.tlog, set(sysids), summary)
        phase = _phases(states, sysids, time_s, n)
        events += _state_events(states, sysids, frames.vehicle_ids)
    if summary is not None:
        events += _summary_events(summary, end_s)
    events.sort(key=lambda e: e["time_s"])

    mission = _mission_name(summary, files.trace)
    hello: dict[str, Any] = {
        "type": "hello",
        "mode": "replay",
        "mission": mission,
        "vehicle_ids": list(frames.vehicle_ids),
        "units": frames.units,
        "origin": None,
        "obstacles": [],
        "obstacle_points_ne_m": _nullable(frames.obstacle_points),
        "geofence": None,
        "waypoints": [],
        "tile_url": None,
        "commands": None,
        "replay": {"frames": int(time_s.size), "duration_s": round(duration_s, 3)},
    }
    pos = frames.position
    data: dict[str, Any] = {
        "time_s": (np.round(time_s, 3) + 0.0).tolist(),
        "position_ne_m": _nullable(pos[:, :, :2]),
        "altitude_m": _nullable(-pos[:, :, 2]) if frames.flight and pos.shape[2] == 3 else None,
        "active": frames.active.astype(np.int8).tolist(),
        "target_ne_m": _targets(frames.target),
        "phase": phase,
        "events": events,
    }
    return Replay(hello=hello, data=data)


# --- which files ----------------------------------------------------------------------------


def flight_files(path: Path) -> FlightFiles:
    """The trace, tlog and summary of the flight ``path`` names (any of the three), or the
    experiment trace ``path`` alone."""
    name = path.name
    for suffix in (_TRACE_SUFFIX, _TLOG_SUFFIX, _SUMMARY_SUFFIX):
        if name.endswith(suffix) and len(name) > len(suffix):
            stem = name[: -len(suffix)]
            break
    else:
        if name.endswith(".npz"):
            return FlightFiles(trace=path, tlog=None, summary=None)
        raise UserError(f"{path}: expected a flight's .trace.npz, .tlog or .summary.json, "
                        "or an experiment trace .npz")
    if suffix != _TRACE_SUFFIX and not path.is_file():
        raise UserError(f"{path}: no such file" if not path.exists() else f"{path}: not a regular file")
    d = path.parent
    trace = d / f"{stem}{_TRACE_SUFFIX}"
    tlog = d / f"{stem}{_TLOG_SUFFIX}"
    summary = d / f"{stem}{_SUMMARY_SUFFIX}"
    if suffix == _SUMMARY_SUFFIX and not trace.exists():
        # a --summary copy elsewhere, or renamed: the log file names are in the summary itself
        logged = _logged_stem(_read_summary(path))
        if logged is not None and (d / f"{logged}{_TRACE_SUFFIX}").exists():
            trace, tlog = d / f"{logged}{_TRACE_SUFFIX}", d / f"{logged}{_TLOG_SUFFIX}"
    if suffix != _TRACE_SUFFIX and not trace.exists():
        raise UserError(f"{path}: no trace of this flight beside it ({trace.name})")
    return FlightFiles(
        trace=trace,
        tlog=tlog if tlog.is_file() else None,
        summary=path if suffix == _SUMMARY_SUFFIX else summary if summary.is_file() else None,
    )


def _logged_stem(summary: dict[str, Any]) -> str | None:
    """``<mission>-<yyyymmdd-hhmmss>`` as flight_log_paths names the logs of this summary."""
    mission, started = summary.get("mission"), summary.get("started_utc")
    if not isinstance(mission, str) or not isinstance(started, str):
        return None
    try:
        when = datetime.strptime(started, "%Y-%m-%dT%H:%M:%SZ").strftime("%Y%m%d-%H%M%S")
    except ValueError:
        return None
    return f"{re.sub(r'[^A-Za-z0-9_.-]+', '-', mission).strip('-') or 'flight'}-{when}"


def _mission_name(summary: dict[str, Any] | None, trace: Path) -> str:
    if summary is not None and isinstance(summary.get("mission"), str) and summary["mission"]:
        return str(summary["mission"])
    name = trace.name
    stem = name[: -len(_TRACE_SUFFIX)] if name.endswith(_TRACE_SUFFIX) else trace.stem
    m = _STAMPED.match(stem)
    return m.group("mission") if m else stem


def _read_summary(path: Path) -> dict[str, Any]:
    data = parse_json(read_text_bounded(path, limit_bytes=RESULTS_LIMIT, what="flight summary"),
                      str(path))
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a flight summary (a JSON object)")
    return data


# --- the trace ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Frames:
    """The kept frames of a trace (F of T ticks), N vehicles in D dimensions."""

    time_s: NDArray[np.float64]        # (F,)
    position: NDArray[np.float64]      # (F, N, D)
    active: NDArray[np.bool_]          # (F, N)
    target: NDArray[np.float64]        # (F, D)
    obstacle_points: NDArray[np.float64]
    vehicle_ids: tuple[str, ...]
    units: str
    flight: bool                       # a flight recorder's (streamed) trace: NED metres


def frame_indices(ticks: int, limit: int = MAX_FRAMES) -> NDArray[np.int64]:
    """At most ``limit`` tick indices, evenly spread, the first and the last kept."""
    if ticks <= limit:
        return np.arange(ticks, dtype=np.int64)
    return np.unique(np.rint(np.linspace(0, ticks - 1, limit)).astype(np.int64))


def _read_frames(path: Path) -> _Frames:
    check_regular_file(path, limit_bytes=TRACE_LIMIT, what="trace file")
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"{path}: no such trace file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise UserError(f"{path}: not a swarmctl trace (.npz): {_why(err)}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise UserError(f"{path}: not a swarmctl trace (.npz): a single .npy array")
    with data:
        try:
            return _frames(data, path)
        except KeyError as err:
            raise UserError(f"{path}: not a swarmctl trace: it lacks array {err}") from None
        except (ValueError, TypeError, EOFError, OSError, zipfile.BadZipFile, zlib.error) as err:
            raise UserError(f"{path}: inconsistent trace: {_why(err)}") from None


def _why(err: BaseException) -> str:
    return one_line(str(err) or type(err).__name__, 200)


def _frames(data: np.lib.npyio.NpzFile, path: Path) -> _Frames:
    version = int(data["format_version"]) if "format_version" in data.files else 1
    vehicle_ids = tuple(str(s) for s in np.atleast_1d(data["vehicle_ids"]))
    obstacles = np.asarray(data["obstacle_points"], dtype=np.float64)
    obstacles = obstacles.reshape(-1, 2) if obstacles.size else np.zeros((0, 2))
    units = str(data["units"]) if "units" in data.files else "m"
    flight = version >= STREAMED_FORMAT_VERSION
    if flight:
        time_s, position, active, target = _streamed(data, path)
    else:
        times = np.asarray(data["time_s"], dtype=np.float64).reshape(-1)
        ticks = times.shape[0]
        arrays = {name: np.asarray(data[name]) for name in ("position", "active", "target")}
        for name, array in arrays.items():
            if array.ndim < 2 or array.shape[0] != ticks:
                raise ValueError(f"{name} {array.shape} for {ticks} ticks")
        keep = frame_indices(ticks)
        time_s = times[keep]
        position = arrays["position"][keep].astype(np.float64)
        active = arrays["active"][keep].astype(bool)
        target = arrays["target"][keep].astype(np.float64)
    n = len(vehicle_ids)
    f = time_s.shape[0]
    if position.ndim != 3 or position.shape[:2] != (f, n) or position.shape[2] not in (2, 3):
        raise ValueError(f"positions {position.shape} for {f} frames of {n} vehicles in 2 or 3 axes")
    if active.shape != (f, n):
        raise ValueError(f"active flags {active.shape} for {f} frames of {n} vehicles")
    if target.ndim != 2 or target.shape[0] != f or target.shape[1] < 2:
        raise ValueError(f"targets {target.shape} for {f} frames")
    return _Frames(time_s=time_s, position=position, active=active, target=target,
                   obstacle_points=obstacles, vehicle_ids=vehicle_ids, units=units, flight=flight)


def _streamed(data: np.lib.npyio.NpzFile, path: Path) -> tuple[NDArray[Any], ...]:
    """The kept ticks' fields of a streamed trace, read piece by piece (bounded memory)."""
    dtype = data["tick_dtype"].dtype
    count = int(data["tick_count"])
    if dtype.names is None or dtype.fields is None or not set(_FIELDS) <= set(dtype.names):
        raise ValueError(f"tick records without the fields {', '.join(_FIELDS)}")
    archive = data.zip
    assert archive is not None  # an open NpzFile
    size = archive.getinfo("ticks").file_size
    if count < 0 or size != count * dtype.itemsize:
        raise ValueError(f"{size} bytes of ticks for {count} records of {dtype.itemsize} bytes")
    keep = frame_indices(count)
    out = {name: np.empty((keep.size, *dtype.fields[name][0].shape), dtype=dtype.fields[name][0].base)
           for name in _FIELDS}
    per_piece = max(1, _READ_BYTES // dtype.itemsize)
    start = j = 0
    with archive.open("ticks") as fh:
        while start < count:
            k = min(per_piece, count - start)
            want = k * dtype.itemsize
            buf = bytearray()
            while len(buf) < want:
                piece = fh.read(want - len(buf))
                if not piece:
                    raise ValueError(f"the ticks end after {start * dtype.itemsize + len(buf)} "
                                     f"of {size} bytes")
                buf += piece
            records = np.frombuffer(bytes(buf), dtype=dtype)
            hi = int(np.searchsorted(keep, start + k))
            picked = keep[j:hi] - start
            for name in _FIELDS:
                out[name][j:hi] = records[name][picked]
            j, start = hi, start + k
    return (out["time_s"].astype(np.float64), out["position"].astype(np.float64),
            out["active"].astype(bool), out["target"].astype(np.float64))


def _nullable(values: NDArray[Any]) -> Any:
    """Rounded to centimetres as nested lists, non-finite values as None."""
    r = np.round(np.asarray(values, dtype=np.float64), 2) + 0.0  # + 0.0: no "-0.0"
    finite = np.isfinite(r)
    if finite.all():
        return r.tolist()
    obj = r.astype(object)
    obj[~finite] = None
    return obj.tolist()


def _targets(target: NDArray[np.float64]) -> list[list[float] | None]:
    ne = np.round(target[:, :2], 2) + 0.0
    finite = np.isfinite(ne)
    ok: list[bool] = (finite[:, 0] & finite[:, 1]).tolist()
    rows: list[list[float]] = ne.tolist()
    return [row if good else None for row, good in zip(rows, ok, strict=True)]


# --- the tlog -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _State:
    time_s: float           # on the trace's clock
    armed: bool
    mode: str


def _system_ids(summary: dict[str, Any], vehicle_ids: tuple[str, ...]) -> dict[int, int] | None:
    """System id -> vehicle index, from the summary's vehicles; None unless the entries are
    clear (a system id or a vehicle twice, an entry without both)."""
    listed = summary.get("vehicles")
    if not isinstance(listed, list) or not listed:
        return None
    index = {v: i for i, v in enumerate(vehicle_ids)}
    out: dict[int, int] = {}
    for v in listed:
        if not isinstance(v, dict):
            return None
        vid, sid = v.get("vehicle_id"), v.get("system_id")
        if not isinstance(vid, str) or type(sid) is not int or sid in out:
            return None
        if vid not in index:
            continue  # not in the trace: its heartbeats are not shown
        if index[vid] in out.values():
            return None
        out[sid] = index[vid]
    return out or None


def _mode_namer() -> Callable[[int, int], str]:
    from swarmctl.link.autopilots import PROFILES  # pymavlink's dialect: only with a tlog

    by_autopilot = {p.mav_autopilot: p for p in PROFILES.values()}

    def name(autopilot: int, custom_mode: int) -> str:
        profile = by_autopilot.get(autopilot)
        return profile.mode_name(custom_mode) if profile is not None else f"mode {custom_mode}"

    return name


def _crc_ok(frame: mmap.mmap, at: int, header: int, length: int, crc_extra: int) -> bool:
    from swarmctl.link.framing import crc16_mcrf4xx  # the link package: only with a tlog

    end = at + header + length
    crc = crc16_mcrf4xx(bytes(frame[at + 1: end]), crc_extra)
    return bool(frame[end] | frame[end + 1] << 8 == crc)


def _read_tlog(path: Path, wanted: set[int], summary: dict[str, Any] | None) -> dict[int, list[_State]]:
    """Each wanted vehicle's (armed, mode) changes, timed on the trace's clock.

    Frames are walked by their headers; only HEARTBEAT and TIMESYNC payloads are read
    (CRC-checked). A truncated last frame ends the walk; a damaged stretch is skipped
    to the next plausible stamped frame.
    """
    check_regular_file(path, limit_bytes=TRACE_LIMIT, what="tlog")
    name_of = _mode_namer()
    beats: dict[int, list[tuple[float, bool, str]]] = {s: [] for s in wanted}
    last: dict[int, tuple[bool, str]] = {}
    gcs: set[int] = set()
    anchors: list[tuple[float, float]] = []   # (wall s, controller clock s)
    first_wall: float | None = None
    last_wall = 0.0
    try:
        with path.open("rb") as fh:
            if path.stat().st_size == 0:
                return {}
            with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
                size = len(m)
                at = 0
                while at + 8 + 8 <= size:
                    magic = m[at + 8]
                    length = m[at + 9]
                    if magic == _V2:
                        header = 10
                        total = header + length + 2 + (13 if m[at + 10] & _SIGNED else 0)
                        if at + 8 + header > size:
                            break
                        sysid = m[at + 8 + 5]
                        msgid = m[at + 8 + 7] | m[at + 8 + 8] << 8 | m[at + 8 + 9] << 16
                    elif magic == _V1:
                        header = 6
                        total = header + length + 2
                        sysid = m[at + 8 + 3]
                        msgid = m[at + 8 + 5]
                    else:
                        at = _resync(m, at + 1, first_wall)
                        continue
                    if at + 8 + total > size:
                        break  # the last frame, cut short
                    wall = _STAMP.unpack_from(m, at)[0] / 1e6
                    if first_wall is None:
                        first_wall = wall
                    elif abs(wall - first_wall) > _MAX_TLOG_GAP_S:
                        at = _resync(m, at + 1, first_wall)
                        continue
                    last_wall = max(last_wall, wall)
                    frame_at = at + 8
                    if msgid == _HEARTBEAT_ID and (sysid in wanted or sysid not in gcs):
                        if _crc_ok(m, frame_at, header, length, _HEARTBEAT_CRC_EXTRA):
                            payload = bytes(m[frame_at + header: frame_at + header + length])
                            custom, mav_type, autopilot, base, _, _ = _HEARTBEAT.unpack(
                                payload[: _HEARTBEAT.size].ljust(_HEARTBEAT.size, b"\x00"))
                            if mav_type == _MAV_TYPE_GCS:
                                gcs.add(sysid)
                            elif sysid in wanted and autopilot != _MAV_AUTOPILOT_INVALID:
                                state = (bool(base & _SAFETY_ARMED), str(name_of(autopilot, custom)))
                                if last.get(sysid) != state:
                                    last[sysid] = state
                                    beats[sysid].append((wall, *state))
                    elif (msgid == _TIMESYNC_ID and sysid in gcs
                          and _crc_ok(m, frame_at, header, length, _TIMESYNC_CRC_EXTRA)):
                        payload = bytes(m[frame_at + header: frame_at + header + length])
                        tc1, ts1 = _TIMESYNC.unpack(
                            payload[: _TIMESYNC.size].ljust(_TIMESYNC.size, b"\x00"))
                        if tc1 == 0 and ts1 > 0:  # the controller's request: ts1 = its clock
                            anchors.append((wall, ts1 / 1e9))
                    at += 8 + total
    except OSError as err:
        raise UserError(f"{path}: cannot read the tlog: {err.strerror or err}") from None
    if first_wall is None:
        return {}
    to_clock = _wall_to_clock(anchors, first_wall, last_wall, summary)
    return {s: [_State(to_clock(w), armed, mode) for w, armed, mode in changes]
            for s, changes in beats.items() if changes}


def _resync(m: mmap.mmap, start: int, first_wall: float | None) -> int:
    """The next offset from ``start`` that looks like a stamp followed by a frame's magic."""
    size = len(m)
    at = start
    while at + 9 < size:
        hit = min((i for i in (m.find(bytes((_V2,)), at + 8), m.find(bytes((_V1,)), at + 8)) if i >= 0),
                  default=-1)
        if hit < 0:
            return size
        cand = hit - 8
        wall = _STAMP.unpack_from(m, cand)[0] / 1e6
        if first_wall is None or abs(wall - first_wall) <= _MAX_TLOG_GAP_S:
            return cand
        at = cand + 1
    return size


def _wall_to_clock(anchors: list[tuple[float, float]], first_wall: float, last_wall: float,
                   summary: dict[str, Any] | None) -> Any:
    """Wall time (the tlog's stamps) -> the controller's clock (the trace's ``time_s``).

    With two or more of the controller's TIMESYNC requests: a least-squares line through
    them (it finds a SITL speed-up too). With one: that offset at real-time speed.
    Without: the tlog's first frame at clock zero (the network opens with the clock),
    at the speed the summary's duration gives over the tlog's span, or real time.
    """
    if len(anchors) >= 2:
        walls = np.array([a[0] for a in anchors])
        clocks = np.array([a[1] for a in anchors])
        if np.ptp(walls) > 0:
            slope, offset = np.polyfit(walls - first_wall, clocks, 1)
            if slope > 0:
                return lambda w: float(offset + slope * (w - first_wall))
    if anchors:
        w0, c0 = anchors[0]
        return lambda w: float(c0 + (w - w0))
    speed = 1.0
    duration = summary.get("duration_s") if summary is not None else None
    span = last_wall - first_wall
    if isinstance(duration, int | float) and duration > 0 and span > 0:
        ratio = float(duration) / span
        speed = 1.0 if 0.8 <= ratio <= 1.25 else ratio
    return lambda w: float((w - first_wall) * speed)


def _phases(states: dict[int, list[_State]], sysids: dict[int, int], time_s: NDArray[np.float64],
            n: int) -> list[list[str | None]]:
    """[F][N]: each vehicle's latest (armed, mode) at each kept frame, None before any."""
    grid = np.full((time_s.size, n), None, dtype=object)
    for sid, changes in states.items():
        i = sysids.get(sid)
        if i is None or not changes:
            continue
        labels = np.array([None, *(f"{'armed' if c.armed else 'disarmed'} {c.mode}" for c in changes)],
                          dtype=object)
        at = np.searchsorted(np.array([c.time_s for c in changes]), time_s, side="right")
        grid[:, i] = labels[at]
    rows: list[list[str | None]] = grid.tolist()
    return rows


def _state_events(states: dict[int, list[_State]], sysids: dict[int, int],
                  vehicle_ids: tuple[str, ...]) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = []
    for sid, changes in states.items():
        vid = vehicle_ids[sysids[sid]]
        before: _State | None = None
        for c in changes:
            texts = []
            if before is None:
                texts.append(f"{vid}: {'armed' if c.armed else 'disarmed'}, mode {c.mode}")
            else:
                if c.armed != before.armed:
                    texts.append(f"{vid}: {'armed' if c.armed else 'disarmed'}")
                if c.mode != before.mode:
                    texts.append(f"{vid}: mode {before.mode} -> {c.mode}")
            events += [{"time_s": round(c.time_s, 3), "level": "info", "text": t} for t in texts]
            before = c
    return events


def _summary_events(summary: dict[str, Any], end_s: float) -> list[dict[str, Any]]:
    """Warnings from the summary: crashes and losses when they happened, notes at the end."""
    out: list[dict[str, Any]] = []

    def add(time_s: Any, text: str, level: str = "warning") -> None:
        t = float(time_s) if isinstance(time_s, int | float) and np.isfinite(time_s) else end_s
        out.append({"time_s": round(t, 3), "level": level, "text": one_line(text, 300)})

    vehicles = summary.get("vehicles")
    for v in vehicles if isinstance(vehicles, list) else []:
        if not isinstance(v, dict):
            continue
        vid = str(v.get("vehicle_id", "?"))
        if v.get("crashed") is True:
            add(v.get("first_crash_s"), f"{vid}: crashed")
        if v.get("lost") is True:
            add(v.get("first_lost_s"), f"{vid}: lost")
        if isinstance(v.get("note"), str) and v["note"]:
            add(None, f"{vid}: {v['note']}")
    for key, prefix, level in (("notes", "", "info"), ("log_errors", "log error: ", "warning")):
        items = summary.get(key)
        for item in items if isinstance(items, list) else []:
            add(None, prefix + (item if isinstance(item, str) else json.dumps(item)), level)
    return out
