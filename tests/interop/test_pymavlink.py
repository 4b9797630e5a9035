"""pymavlink's mavutil, as a second independent client, flies a SITL vehicle over real UDP."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink import mavutil

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from tests.interop.conftest import free_udp_port

SPEEDUP = 5.0
pytestmark = pytest.mark.timeout(60)


async def _recv(conn, msg_type: str, predicate=lambda m: True, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=msg_type, blocking=False)
        if msg is not None and predicate(msg):
            return msg
        if msg is None:
            await asyncio.sleep(0.005)
    raise AssertionError(f"no {msg_type} within {timeout_s} s")


async def test_pymavlink_udpin_sees_stream_arms_flies_and_lands() -> None:
    port = free_udp_port()
    cfg = SimConfig(
        vehicles=(VehicleConfig(1, "ardupilot"),), ports=PortsConfig(base_port=port), speedup=SPEEDUP
    )
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    try:
        async with Simulator(cfg) as sim:
            hb = await _recv(conn, "HEARTBEAT")
            assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
            assert conn.target_system == 1
            await _recv(conn, "GLOBAL_POSITION_INT")
            # mavutil's own mode mapping for ArduCopter must understand our numbers.
            conn.set_mode("GUIDED")
            ack = await _recv(conn, "COMMAND_ACK", lambda m: m.command == 176)
            assert ack.result == 0
            assert (await _recv(conn, "HEARTBEAT", lambda m: m.custom_mode == 4)).custom_mode == 4
            conn.arducopter_arm()
            await _recv(conn, "COMMAND_ACK", lambda m: m.command == 400 and m.result == 0)
            conn.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, math.nan, math.nan, math.nan, 4.0)
            await _recv(conn, "COMMAND_ACK", lambda m: m.command == 22 and m.result == 0)
            await _recv(conn, "GLOBAL_POSITION_INT", lambda m: m.relative_alt > 3700, 10.0)
            for _ in range(15):
                conn.mav.set_position_target_local_ned_send(
                    0, 1, 1, 1, 0x0DC7, 0, 0, 0, 0.0, 3.0, 0.0, 0, 0, 0, 0, 0
                )
                await asyncio.sleep(0.1 / SPEEDUP * 5)
            lpn = await _recv(conn, "LOCAL_POSITION_NED", lambda m: m.vy > 2.5)
            assert abs(lpn.vx) < 0.2
            assert sim.truth(1).position_ned_m[1] > 2.0
            conn.set_mode("LAND")
            await _recv(
                conn,
                "HEARTBEAT",
                lambda m: not m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                20.0,
            )
            assert sim.truth(1).position_ned_m[2] == 0.0
    finally:
        conn.close()
