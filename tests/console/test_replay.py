"""swarmctl replay: a flight's logs (or an experiment trace) as the console's replay."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from swarmctl.console import replay as replay_mod
from swarmctl.console.replay import MAX_FRAMES, flight_files, frame_indices, load_replay
from swarmctl.errors import UserError
from swarmctl.telemetry.recorder import TraceRecorder
from swarmctl.trace import RULES, Trace

STEM = "demo-20260101-120000"
IDS = ("px4-1", "px4-2")
WALL0 = 1_767_268_800.0           # the tlog's first stamp (2026-01-01 12:00:00 UTC)
SPEED, OFFSET = 2.0, 5.0          # controller clock = OFFSET + SPEED * (wall - WALL0)


def clock_of(wall: float) -> float:
    return OFFSET + SPEED * (wall - WALL0)


# --- traces -----------------------------------------------------------------------------------


def make_trace(ticks: int, n: int = 2, d: int = 2, *, units: str = "m") -> Trace:
    rng = np.random.default_rng(1)
    pos = rng.normal(0.0, 20.0, (ticks, n, d))
    target = np.tile(np.array([40.0, 10.0, -10.0][:d]), (ticks, 1))
    target[0] = np.nan
    return Trace(
        time_s=np.arange(ticks, dtype=np.float64) * 0.1,
        position=pos,
        velocity=np.zeros((ticks, n, d)),
        active=np.arange(ticks * n).reshape(ticks, n) % 3 != 0,
        weights={r: np.zeros((ticks, n)) for r in RULES},
        vectors={r: np.zeros((ticks, n, d)) for r in RULES},
        target=target,
        obstacle_points=np.array([[1.234, 5.678], [2.0, 3.0]]),
        vehicle_ids=IDS[:n] if n <= len(IDS) else (),
        units=units,
    )


@dataclass
class Tick:
    time_s: float
    position_ned_m: NDArray[np.float64]
    velocity_ned_m_s: NDArray[np.float64]
    active: NDArray[np.bool_]
    output: Any
    target_ne_m: NDArray[np.float64] | None


def record_streamed(path: Path, trace: Trace) -> Path:
    """``trace`` written as the flight recorder writes (layout 2), tick by tick."""
    rec = TraceRecorder(trace.vehicle_ids, path=path, obstacle_points_ne_m=trace.obstacle_points,
                        altitude_m=10.0, chunk_bytes=4096, drop_when_behind=False)
    for k in range(trace.ticks):
        t = trace.target[k, :2]
        rec(Tick(float(trace.time_s[k]), trace.position[k], trace.velocity[k], trace.active[k], None,
                 None if np.isnan(t).any() else t))
    rec.close()
    assert rec.error is None and rec.written == trace.ticks
    return path


# --- tlogs ------------------------------------------------------------------------------------

PX4 = 12
LOITER = (4 << 16) | (3 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
OFFBOARD = 6 << 16


def tlog_frames(beats: list[tuple[float, int, bool, int]]) -> bytes:
    """A tlog: the controller (system 255) heartbeats and TIMESYNC requests (ts1 = its clock),
    then the vehicles' HEARTBEATs ``(wall s, system id, armed, custom_mode)``."""
    from pymavlink.dialects.v20 import common as mavlink

    links: dict[int, Any] = {}

    def link(sysid: int) -> Any:
        if sysid not in links:
            links[sysid] = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1 if sysid != 255 else 190)
        return links[sysid]

    frames: list[tuple[float, bytes]] = []
    for w in (0.0, 4.0, 8.0, 12.0):
        gcs = link(255)
        frames.append((WALL0 + w, gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                       0, 0, 0).pack(gcs)))
        ns = round(clock_of(WALL0 + w + 0.5) * 1e9)
        frames.append((WALL0 + w + 0.5, gcs.timesync_encode(0, ns).pack(gcs)))
    for wall, sysid, armed, mode in beats:
        v = link(sysid)
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        frames.append((wall, v.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, PX4, base, mode, 4).pack(v)))
        # a vehicle's own TIMESYNC request (its boot clock): never an anchor
        frames.append((wall, v.timesync_encode(0, 123_000_000_000).pack(v)))
    frames.sort(key=lambda f: f[0])
    return b"".join(struct.pack(">Q", round(w * 1e6)) + f for w, f in frames)


BEATS = [
    (WALL0 + 1.0, 1, False, LOITER),
    (WALL0 + 2.0, 1, False, LOITER),     # no change: no event
    (WALL0 + 3.0, 1, True, TAKEOFF),
    (WALL0 + 6.0, 1, True, OFFBOARD),
    (WALL0 + 2.0, 2, False, LOITER),
    (WALL0 + 9.0, 2, True, LOITER),
]


def write_summary(path: Path, **extra: Any) -> Path:
    body = {
        "mission": "demo",
        "started_utc": "2026-01-01T12:00:00Z",
        "duration_s": 30.0,
        "notes": ["stopped by Ctrl-C"],
        "log_errors": ["x.tlog: disk full"],
        "vehicles": [
            {"vehicle_id": "px4-1", "system_id": 1, "crashed": False, "lost": False, "note": ""},
            {"vehicle_id": "px4-2", "system_id": 2, "crashed": True, "lost": False,
             "first_crash_s": 12.5, "note": ""},
        ],
    }
    body.update(extra)
    path.write_text(json.dumps(body), encoding="utf-8")
    return path


def flight_logs(tmp_path: Path, *, ticks: int = 301, d: int = 3, tlog: bool = True,
                summary: bool = True) -> Path:
    """A flight's three log files in ``tmp_path``; returns the trace's path."""
    trace = make_trace(ticks, 2, d)
    path = record_streamed(tmp_path / f"{STEM}.trace.npz", trace)
    if tlog:
        (tmp_path / f"{STEM}.tlog").write_bytes(tlog_frames(BEATS))
    if summary:
        write_summary(tmp_path / f"{STEM}.summary.json")
    return path


# --- the trace's arrays -------------------------------------------------------------------------


def test_layout1_2d_arrays(tmp_path: Path) -> None:
    trace = make_trace(50, 2, 2)
    r = load_replay(trace.save(tmp_path / "episode.npz"))
    h, data = r.hello, r.data
    assert h["type"] == "hello" and h["mode"] == "replay" and h["commands"] is None
    assert h["mission"] == "episode" and h["vehicle_ids"] == list(IDS) and h["units"] == "m"
    assert h["replay"] == {"frames": 50, "duration_s": 4.9}
    assert h["obstacle_points_ne_m"] == [[1.23, 5.68], [2.0, 3.0]]
    assert len(data["time_s"]) == 50 and data["time_s"][-1] == 4.9
    pos = np.array(data["position_ne_m"])
    assert pos.shape == (50, 2, 2)
    np.testing.assert_array_equal(pos, np.round(trace.position, 2))
    assert data["altitude_m"] is None
    assert data["active"] == trace.active.astype(int).tolist()
    assert data["target_ne_m"][0] is None and data["target_ne_m"][1] == [40.0, 10.0]
    assert data["phase"] is None and data["events"] == []
    json.dumps(data, allow_nan=False)  # strict JSON: no NaN anywhere


def test_layout1_3d_experiment_has_no_altitude(tmp_path: Path) -> None:
    r = load_replay(make_trace(10, 2, 3, units="unit").save(tmp_path / "ep3.npz"))
    assert r.hello["units"] == "unit"
    assert np.array(r.data["position_ne_m"]).shape == (10, 2, 2)
    assert r.data["altitude_m"] is None


def test_streamed_3d_flight_altitude_is_minus_down(tmp_path: Path) -> None:
    trace = make_trace(40, 2, 3)
    trace.position[5, 1] = np.nan  # a vehicle without a position
    r = load_replay(record_streamed(tmp_path / f"{STEM}.trace.npz", trace))
    data = r.data
    assert r.hello["mission"] == "demo"  # the file stem without its time stamp
    assert r.hello["replay"]["frames"] == 40
    alt = data["altitude_m"]
    assert alt[5][1] is None and data["position_ne_m"][5][1] == [None, None]
    assert alt[0] == [round(-trace.position[0, 0, 2], 2) + 0.0, round(-trace.position[0, 1, 2], 2) + 0.0]
    assert data["position_ne_m"][3] == np.round(trace.position[3, :, :2], 2).tolist()
    assert data["target_ne_m"][0] is None and data["target_ne_m"][7] == [40.0, 10.0]
    json.dumps(data, allow_nan=False)


def test_rounding_to_centimetres(tmp_path: Path) -> None:
    trace = make_trace(3, 2, 2)
    trace.position[:] = 1.23456
    trace.position[1] = -0.001  # rounds to 0.0, not -0.0
    data = load_replay(trace.save(tmp_path / "r.npz")).data
    assert data["position_ne_m"][0][0] == [1.23, 1.23]
    assert json.dumps(data["position_ne_m"][1]) == "[[0.0, 0.0], [0.0, 0.0]]"


@pytest.mark.parametrize("ticks", [5999, 6000, 6001, 12_345])
def test_frame_indices(ticks: int) -> None:
    idx = frame_indices(ticks)
    assert len(idx) == min(ticks, MAX_FRAMES)
    assert idx[0] == 0 and idx[-1] == ticks - 1
    assert np.all(np.diff(idx) >= 1)
    if ticks > MAX_FRAMES:  # evenly: steps differ by at most one tick
        assert np.ptp(np.diff(idx)) <= 1


def test_decimation_layout1_keeps_last_frame(tmp_path: Path) -> None:
    trace = make_trace(6500, 2, 2)
    r = load_replay(trace.save(tmp_path / "long.npz"))
    assert r.hello["replay"]["frames"] == MAX_FRAMES == len(r.data["time_s"])
    assert r.data["time_s"][0] == 0.0 and r.data["time_s"][-1] == round(float(trace.time_s[-1]), 3)
    assert r.data["position_ne_m"][-1] == np.round(trace.position[-1], 2).tolist()
    assert len(r.data["active"]) == len(r.data["target_ne_m"]) == MAX_FRAMES


def test_decimation_streamed_in_pieces(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Several read pieces (a small piece size) pick the same frames as one whole read."""
    trace = make_trace(6100, 2, 3)
    path = record_streamed(tmp_path / f"{STEM}.trace.npz", trace)
    whole = load_replay(path).data
    monkeypatch.setattr(replay_mod, "_READ_BYTES", 1000)  # about 2 ticks a piece
    pieces = load_replay(path).data
    assert pieces == whole
    idx = frame_indices(6100)
    assert len(whole["time_s"]) == MAX_FRAMES
    assert whole["time_s"] == np.round(trace.time_s[idx], 3).tolist()
    assert whole["position_ne_m"] == np.round(trace.position[idx, :, :2], 2).tolist()
    assert whole["time_s"][-1] == round(float(trace.time_s[-1]), 3)


def test_empty_recording(tmp_path: Path) -> None:
    """A flight that recorded no tick (the recorder saves an empty layout-1 trace)."""
    rec = TraceRecorder(IDS, path=None)
    path = rec.save(tmp_path / f"{STEM}.trace.npz")
    r = load_replay(path)
    assert r.hello["replay"] == {"frames": 0, "duration_s": 0.0}
    assert r.data["time_s"] == [] and r.data["position_ne_m"] == [] and r.data["target_ne_m"] == []


# --- which files ----------------------------------------------------------------------------------


def test_resolution_from_each_log_file(tmp_path: Path) -> None:
    trace = flight_logs(tmp_path)
    for name in (f"{STEM}.trace.npz", f"{STEM}.tlog", f"{STEM}.summary.json"):
        files = flight_files(tmp_path / name)
        assert files.trace == trace
        assert files.tlog == tmp_path / f"{STEM}.tlog"
        assert files.summary == tmp_path / f"{STEM}.summary.json"
    a = load_replay(tmp_path / f"{STEM}.tlog")
    b = load_replay(tmp_path / f"{STEM}.summary.json")
    assert a == b and a.hello["mission"] == "demo"


def test_summary_copy_elsewhere_finds_the_logs_by_its_content(tmp_path: Path) -> None:
    flight_logs(tmp_path)
    copy = tmp_path / "last-flight.summary.json"
    copy.write_bytes((tmp_path / f"{STEM}.summary.json").read_bytes())
    files = flight_files(copy)
    assert files.trace == tmp_path / f"{STEM}.trace.npz" and files.summary == copy


def test_trace_alone_has_no_phase_or_events(tmp_path: Path) -> None:
    path = flight_logs(tmp_path, tlog=False, summary=False)
    r = load_replay(path)
    assert r.data["phase"] is None and r.data["events"] == []


def test_tlog_without_summary_cannot_map_vehicles(tmp_path: Path) -> None:
    path = flight_logs(tmp_path, summary=False)
    assert load_replay(path).data["phase"] is None


# --- errors: one line naming the file ----------------------------------------------------------


def one_line_error(path: Path) -> str:
    with pytest.raises(UserError) as info:
        load_replay(path)
    text = str(info.value)
    assert "\n" not in text and path.name in text, text
    return text


def test_missing_files(tmp_path: Path) -> None:
    assert "no such" in one_line_error(tmp_path / "nothing.trace.npz")
    assert "no such" in one_line_error(tmp_path / "nothing.tlog")
    assert "no such" in one_line_error(tmp_path / "nothing.npz")
    (tmp_path / f"{STEM}.tlog").write_bytes(b"")
    assert "no trace" in one_line_error(tmp_path / f"{STEM}.tlog")
    (tmp_path / "notes.txt").write_text("hi")
    assert "expected" in one_line_error(tmp_path / "notes.txt")


def test_corrupt_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a zip file at all\n" * 10)
    assert "not a swarmctl trace" in one_line_error(bad)
    npy = tmp_path / "array.npz"
    with npy.open("wb") as fh:
        np.save(fh, np.zeros(3))
    one_line_error(npy)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    assert "lacks" in one_line_error(other)
    # a streamed trace cut short (the recorder killed before the zip's directory)
    path = flight_logs(tmp_path / "cut", tlog=False, summary=False)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    one_line_error(path)
    # a summary that is not JSON
    logs = tmp_path / "js"
    flight_logs(logs, tlog=False, summary=False)
    (logs / f"{STEM}.summary.json").write_text("{not json", encoding="utf-8")
    one_line_error(logs / f"{STEM}.summary.json")


def test_inconsistent_layout1(tmp_path: Path) -> None:
    trace = make_trace(10, 2, 2)
    path = trace.save(tmp_path / "t.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["active"] = arrays["active"][:5]
    np.savez(path, **arrays)
    assert "inconsistent" in one_line_error(path)


# --- the tlog: phases and events ---------------------------------------------------------------


def test_phase_and_events_from_the_tlog(tmp_path: Path) -> None:
    path = flight_logs(tmp_path, ticks=301, d=3)  # clock 0.0 .. 30.0 s every 0.1 s
    tlog = tmp_path / f"{STEM}.tlog"
    # a last frame cut short (the flight killed mid-write) is ignored
    tail = struct.pack(">Q", round((WALL0 + 20) * 1e6)) + tlog_frames([(WALL0 + 20, 1, False, LOITER)])[8:30]
    tlog.write_bytes(tlog.read_bytes() + tail)
    r = load_replay(path)
    phase = r.data["phase"]
    times = r.data["time_s"]
    assert len(phase) == len(times) == 301 and all(len(row) == 2 for row in phase)

    def at(t: float) -> list[str | None]:
        return list(phase[round(t * 10)])

    # vehicle 1: LOITER from wall +1 (clock 7), TAKEOFF armed +3 (11), OFFBOARD +6 (17)
    assert at(6.9) == [None, None]
    assert at(7.0)[0] == "disarmed AUTO.LOITER"
    assert at(9.0) == ["disarmed AUTO.LOITER", "disarmed AUTO.LOITER"]  # vehicle 2 from clock 9
    assert at(11.0)[0] == "armed AUTO.TAKEOFF"
    assert at(17.0)[0] == "armed OFFBOARD"
    assert at(23.0) == ["armed OFFBOARD", "armed AUTO.LOITER"]  # vehicle 2 armed at clock 23
    assert at(30.0) == ["armed OFFBOARD", "armed AUTO.LOITER"]

    events = r.data["events"]
    assert [e["time_s"] for e in events] == sorted(e["time_s"] for e in events)
    info = [(e["time_s"], e["text"]) for e in events if e["level"] == "info"]
    assert info == [
        (7.0, "px4-1: disarmed, mode AUTO.LOITER"),
        (9.0, "px4-2: disarmed, mode AUTO.LOITER"),
        (11.0, "px4-1: armed"),
        (11.0, "px4-1: mode AUTO.LOITER -> AUTO.TAKEOFF"),
        (17.0, "px4-1: mode AUTO.TAKEOFF -> OFFBOARD"),
        (23.0, "px4-2: armed"),
        (30.0, "stopped by Ctrl-C"),  # the summary's notes, at the end
    ]
    warnings = [(e["time_s"], e["text"]) for e in events if e["level"] == "warning"]
    assert warnings == [(12.5, "px4-2: crashed"), (30.0, "log error: x.tlog: disk full")]
    json.dumps(r.data, allow_nan=False)


def test_tlog_agrees_with_pymavlink(tmp_path: Path) -> None:
    """pymavlink's own tlog reader sees the same vehicle heartbeats we wrote."""
    from pymavlink import mavutil

    tlog = tmp_path / "x.tlog"
    tlog.write_bytes(tlog_frames(BEATS))
    conn = mavutil.mavlink_connection(str(tlog))
    seen = []
    while (msg := conn.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() != 255:
            seen.append((round(msg._timestamp, 3), msg.get_srcSystem(), msg.custom_mode))
    conn.close()
    assert seen == sorted((round(w, 3), s, m) for w, s, _, m in BEATS)


def test_garbage_in_the_tlog_is_skipped(tmp_path: Path) -> None:
    path = flight_logs(tmp_path)
    tlog = tmp_path / f"{STEM}.tlog"
    raw = tlog.read_bytes()
    tlog.write_bytes(raw[:40] + b"\x00\x13garbage\xfd\x01" + raw[40:])
    r = load_replay(path)
    assert r.data["phase"] is not None
    assert r.data["phase"][-1] == ["armed OFFBOARD", "armed AUTO.LOITER"]


def test_unmappable_summary_gives_no_phase(tmp_path: Path) -> None:
    path = flight_logs(tmp_path)
    write_summary(tmp_path / f"{STEM}.summary.json",
                  vehicles=[{"vehicle_id": "px4-1", "system_id": 1}, {"vehicle_id": "px4-2", "system_id": 1}])
    assert load_replay(path).data["phase"] is None


# --- serving ---------------------------------------------------------------------------------------


def _get(url: str) -> tuple[int, Any]:
    with urllib.request.urlopen(url, timeout=10) as resp:
        return resp.status, json.loads(resp.read())


async def test_console_server_serves_the_replay(tmp_path: Path) -> None:
    from swarmctl.console.server import ConsoleServer

    r = load_replay(flight_logs(tmp_path))
    server = ConsoleServer(hello=r.hello, replay=r.data, host="127.0.0.1", port=0)
    url = await server.start()
    try:
        status, hello = await asyncio.to_thread(_get, url + "api/hello")
        assert status == 200 and hello["mode"] == "replay" and hello["replay"]["frames"] == 301
        status, data = await asyncio.to_thread(_get, url + "api/replay")
        assert status == 200 and len(data["time_s"]) == 301 and data == r.data
    finally:
        await server.close()


def test_swarmctl_replay_subprocess(tmp_path: Path) -> None:
    trace = flight_logs(tmp_path)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmctl", "replay", str(trace.with_name(f"{STEM}.tlog")), "--web", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("swarmctl replay: console at http://127.0.0.1:"), line
        url = line.split(" at ", 1)[1].strip()
        status, hello = _get(url + "api/hello")
        assert status == 200 and hello["mode"] == "replay" and hello["mission"] == "demo"
        status, data = _get(url + "api/replay")
        assert len(data["time_s"]) == hello["replay"]["frames"] == 301
        assert data["phase"] is not None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_swarmctl_replay_bad_file_is_one_line(tmp_path: Path) -> None:
    from swarmctl.cli import main

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    assert main(["replay", str(bad), "--web", "0"]) == 2
    assert main(["replay", str(bad), "--web", "nonsense"]) == 2


def test_wall_to_clock_without_timesync() -> None:
    """No TIMESYNC of the controller in the tlog: the first frame at clock zero, the speed
    from the summary's duration over the tlog's span (real time when they roughly agree)."""
    w2c = replay_mod._wall_to_clock
    assert w2c([], 100.0, 110.0, {"duration_s": 30.0})(105.0) == 15.0   # a 3x SITL
    assert w2c([], 100.0, 110.0, {"duration_s": 9.5})(105.0) == 5.0     # real time
    assert w2c([], 100.0, 110.0, None)(104.0) == 4.0
    assert w2c([(101.0, 50.0)], 100.0, 110.0, None)(104.0) == 53.0     # one anchor
