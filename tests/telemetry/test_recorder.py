"""Flight recorder: .tlog read back by pymavlink and mavlogdump.py; trace saved and reloaded."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.control import TickRecord
from swarmctl.errors import UserError
from swarmctl.flocking import RULES, FlockParams, compute
from swarmctl.link.network import Network
from swarmctl.mission.schema import LogSpec
from swarmctl.telemetry.recorder import TlogWriter, TraceRecorder, flight_log_paths
from swarmctl.trace import Trace

T0 = 1_765_000_000.123456  # a wall-clock time in 2025, seconds since the epoch


def encoder(system_id: int, component_id: int = 1) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


def heartbeat(mav: mavlink.MAVLink) -> bytes:
    msg = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16,
        mavlink.MAV_STATE_ACTIVE, 3)
    return bytes(msg.pack(mav))


def velocity_setpoint(mav: mavlink.MAVLink, target: int, vn: float) -> bytes:
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        1000, target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC7,
        0, 0, 0, vn, 0.5, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def read_tlog(path: Path) -> list[mavlink.MAVLink_message]:
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        msg = conn.recv_match(blocking=False)
        if msg is None:
            break
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    conn.close()
    return out


def test_tlog_round_trip_through_pymavlink(tmp_path: Path) -> None:
    vehicle, gcs = encoder(3), encoder(255, 190)
    path = tmp_path / "flight.tlog"
    with TlogWriter(path) as tlog:
        tlog("in", heartbeat(vehicle), T0)
        tlog("out", velocity_setpoint(gcs, 3, 1.5), T0 + 0.05)
        tlog("in", heartbeat(vehicle), T0 + 1.0)
    assert tlog.frames == 3
    msgs = read_tlog(path)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED",
                                            "HEARTBEAT"]
    assert msgs[0].get_srcSystem() == 3 and msgs[0].custom_mode == 6 << 16
    sp = msgs[1]
    assert sp.get_srcSystem() == 255 and sp.target_system == 3
    assert sp.type_mask == 0x0DC7 and sp.vx == pytest.approx(1.5)
    # pymavlink reads the 8-byte big-endian microsecond stamp into _timestamp
    assert [m._timestamp for m in msgs] == pytest.approx([T0, T0 + 0.05, T0 + 1.0], abs=1e-6)
    assert path.stat().st_size == tlog.bytes


def test_mavlogdump_reads_the_tlog(tmp_path: Path) -> None:
    vehicle = encoder(7)
    path = tmp_path / "flight.tlog"
    with TlogWriter(path) as tlog:
        for k in range(5):
            tlog("in", heartbeat(vehicle), T0 + k)
    script = Path(sys.executable).parent / "mavlogdump.py"
    proc = subprocess.run([sys.executable, str(script), "--types", "HEARTBEAT", str(path)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if "HEARTBEAT" in ln]
    assert len(lines) == 5
    assert "autopilot : 12" in lines[0]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_tlog_as_a_network_tap_records_both_directions_over_real_udp(
        tmp_path: Path) -> None:
    port = _free_udp_port()
    path = tmp_path / "net.tlog"
    vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle_sock.bind(("127.0.0.1", 0))
    vehicle_sock.setblocking(False)
    vehicle = encoder(4)
    try:
        with TlogWriter(path) as tlog:
            async with Network(heartbeat_hz=1.0) as net:
                net.taps.append(tlog)
                await net.open(f"udpin://127.0.0.1:{port}")
                vehicle_sock.sendto(heartbeat(vehicle), ("127.0.0.1", port))
                async with asyncio.timeout(5):
                    while 4 not in net.vehicles:  # noqa: ASYNC110 - no event for arrival
                        await asyncio.sleep(0.01)
                assert net.send_velocity_ned(4, (1.0, -2.0, 0.0))
        msgs = read_tlog(path)
    finally:
        vehicle_sock.close()
    from_vehicle = [m for m in msgs if m.get_srcSystem() == 4]
    to_vehicle = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert from_vehicle and from_vehicle[0].get_type() == "HEARTBEAT"
    assert len(to_vehicle) == 1 and to_vehicle[0].target_system == 4
    assert (to_vehicle[0].vx, to_vehicle[0].vy) == pytest.approx((1.0, -2.0))
    assert to_vehicle[0].type_mask == 0x0DC7


def test_tlog_in_an_uncreatable_directory_is_one_user_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError) as info:
        TlogWriter(tmp_path / "file" / "sub" / "x.tlog")
    assert "cannot create the tlog" in str(info.value) and "\n" not in str(info.value)


# --- trace ---------------------------------------------------------------------------------


def _ticks(n_ticks: int, hold_ticks: int = 2) -> list[TickRecord]:
    """A 4-vehicle swarm: ``hold_ticks`` without law output, then real 2-D law outputs."""
    rng = np.random.default_rng(1)
    params = FlockParams.with_d_min_ratio(perception_radius=12.0, separation_range=8.0,
                                          avoidance_range=8.0, max_speed=3.0)
    pos = np.column_stack([rng.uniform(0, 6, 4), rng.uniform(0, 6, 4), np.full(4, -10.0)])
    vel = np.zeros((4, 3))
    obstacles = np.array([[20.0, 0.0], [20.0, 1.0]])
    target = np.array([40.0, 5.0])
    out: list[TickRecord] = []
    for k in range(n_ticks):
        flocking = k >= hold_ticks
        law = compute(pos[:, :2], vel[:, :2], obstacles, target, params) if flocking else None
        cmd = np.zeros((4, 3))
        if law is not None:
            cmd[:, :2] = law.velocity
        out.append(TickRecord(time_s=0.05 * k, position_ned_m=pos.copy(),
                              velocity_ned_m_s=vel.copy(), command_ned_m_s=cmd,
                              active=np.full(4, flocking), output=law,
                              target_ne_m=target if flocking else None, waypoint_index=0))
        vel = cmd
        pos = pos + 0.05 * vel
    return out


def test_trace_recorder_saves_a_trace_that_loads_back(tmp_path: Path) -> None:
    ids = ("a", "b", "c", "d")
    ticks = _ticks(6)
    rec = TraceRecorder(ids, obstacle_points_ne_m=np.array([[20.0, 0.0], [20.0, 1.0]]),
                        altitude_m=10.0)
    for t in ticks:
        rec(t)
    path = rec.save(tmp_path / "logs" / "f.trace.npz")
    tr = Trace.load(path)
    assert tr.ticks == 6 and tr.vehicles == 4 and tr.vehicle_ids == ids and tr.units == "m"
    assert tr.time_s == pytest.approx([0.05 * k for k in range(6)])
    assert np.array_equal(tr.position[3], ticks[3].position_ned_m)
    assert tr.active[:2].sum() == 0 and tr.active[2:].all()
    for r in RULES:
        assert tr.weights[r].shape == (6, 4) and tr.vectors[r].shape == (6, 4, 3)
        assert not tr.weights[r][:2].any(), "hold ticks record zero weights"
        out = ticks[4].output
        assert out is not None
        assert np.allclose(tr.vectors[r][4, :, :2], out.vectors[r])
        assert not tr.vectors[r][..., 2].any(), "2-D law vectors are padded with zero down"
    assert tr.weights["migration"][4] == pytest.approx(ticks[4].output.weights["migration"])  # type: ignore[union-attr]
    assert np.isnan(tr.target[0]).all()
    assert tr.target[3] == pytest.approx([40.0, 5.0, -10.0])
    assert tr.obstacle_points.shape == (2, 2)


def test_trace_recorder_streams_every_tick_in_chunks(tmp_path: Path) -> None:
    """Chunks of 3 ticks (a tiny chunk_bytes): 25 ticks are 9 chunks, read back whole and in order
    (the recorder no longer thins: it holds at most ``buffers`` chunks, the file holds every tick)."""
    ticks = _ticks(25)
    rec = TraceRecorder(("a", "b", "c", "d"), path=tmp_path / "f.trace.npz", drop_when_behind=False,
                        chunk_bytes=3 * 900)
    for t in ticks:
        rec.on_tick(t)
    assert rec.chunk_ticks == 3 and rec.memory_bytes <= 3 * 3 * 900
    tr = Trace.load(rec.save(tmp_path / "f.trace.npz"))
    assert len(rec) == rec.written == tr.ticks == 25 and rec.dropped == 0
    assert tr.time_s == pytest.approx([t.time_s for t in ticks])
    assert all(np.array_equal(tr.position[k], t.position_ned_m) for k, t in enumerate(ticks))
    assert all(np.array_equal(tr.active[k], t.active) for k, t in enumerate(ticks))


def test_empty_recorder_gives_an_empty_trace() -> None:
    tr = TraceRecorder(("a", "b")).trace()
    assert tr.ticks == 0 and tr.position.shape == (0, 2, 3)


def test_flight_log_paths_are_named_after_mission_and_utc_start(tmp_path: Path) -> None:
    paths = flight_log_paths(LogSpec(directory=tmp_path), "paper metres",
                             datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC))
    assert paths.tlog == tmp_path / "paper-metres-20260102-030405.tlog"
    assert paths.trace.name == "paper-metres-20260102-030405.trace.npz"
    assert paths.summary.name == "paper-metres-20260102-030405.summary.json"


def test_swarmctl_plot_draws_a_recorded_flight_trace(tmp_path: Path) -> None:
    from swarmctl.cli import main

    rec = TraceRecorder(("a", "b", "c", "d"), obstacle_points_ne_m=np.array([[20.0, 0.0]]),
                        altitude_m=10.0)
    for t in _ticks(12):
        rec(t)
    path = rec.save(tmp_path / "flight.trace.npz")
    assert main(["plot", str(path), "--out", str(tmp_path / "figs")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert pngs == ["flight.trace-rules-d0.png", "flight.trace-trajectories.png"]
    assert all((tmp_path / "figs" / p).stat().st_size > 10_000 for p in pngs)
