"""Setpoint semantics per flavour, one test per row of docs/sitl.md's parity table (sources there)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from tests.sitl.client import fly_up, stream_velocity
from tests.sitl.conftest import Factory

VEL_ONLY = 0x0DC7  # position, acceleration, yaw and yaw rate ignored
ACC_ONLY = 0x0C3F  # position, velocity, yaw and yaw rate ignored
POS_ONLY = 0x0DF8
POS_ACC = 0x0C38  # position and acceleration, no velocity
RATE_ONLY_VEL = 0x05C7  # velocity and yaw rate (yaw ignored)
FORCE = 1 << 9


def _sp(
    client, target: int, mask: int, frame: int = mavlink.MAV_FRAME_LOCAL_NED, pos=(0.0, 0.0, 0.0),
    vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw: float = 0.0, yaw_rate: float = 0.0,
) -> None:  # fmt: skip
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate
    )
    client.send(msg)


async def _flying_setpoints(sim, client, flavour: str) -> None:
    """Airborne at 5 m and following setpoints (PX4 OFFBOARD, ArduPilot GUIDED)."""
    await fly_up(sim, client, 1, alt_m=5.0)
    if flavour == "px4":
        await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 0.3)
        assert await client.command_ack(sim, 1, 176, 1, 6, 0) == 0
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 1.0)  # settled


async def _stream(sim, client, seconds: float, **kw) -> None:
    for _ in range(round(seconds * 10)):
        _sp(client, 1, **kw)
        await sim.advance(0.1)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_offset_frames_px4_drops_ardupilot_flies_from_here(make_sim: Factory, flavour: str) -> None:
    sim, client = await make_sim(flavour=flavour)
    await _flying_setpoints(sim, client, flavour)
    start = np.array(sim.truth(1).position_ned_m)
    rejected = sim.by_system_id[1].rejected_setpoints
    frame = mavlink.MAV_FRAME_LOCAL_OFFSET_NED
    # (PX4 keeps its offboard signal from a LOCAL_NED velocity hold sent alongside)
    for _ in range(60):
        _sp(client, 1, POS_ONLY, frame, pos=(6.0, 0.0, 0.0))
        if flavour == "px4":
            _sp(client, 1, VEL_ONLY)
        await sim.advance(0.1)
    moved = np.array(sim.truth(1).position_ned_m) - start
    if flavour == "px4":
        assert np.linalg.norm(moved) < 0.3 and sim.by_system_id[1].rejected_setpoints >= rejected + 60
    else:
        # each setpoint re-reads "6 m ahead of here": it keeps flying north
        assert moved[0] > 6.0 and abs(moved[1]) < 0.3


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_acceleration_only_setpoints_accelerate_the_vehicle(make_sim: Factory, flavour: str) -> None:
    sim, client = await make_sim(flavour=flavour)
    await _flying_setpoints(sim, client, flavour)
    await _stream(sim, client, 2.0, mask=ACC_ONLY, acc=(1.0, 0.0, 0.0))
    v = sim.truth(1).velocity_ned_m_s
    assert 1.2 < v[0] < 2.2 and abs(v[1]) < 0.2 and abs(v[2]) < 0.2  # about 1 m/s^2 for 2 s, lagged


@pytest.mark.parametrize(("flavour", "limit_deg_s"), [("px4", 200.0), ("ardupilot", 60.0)])
async def test_yaw_rate_is_applied_up_to_the_autopilots_limit(
    make_sim: Factory, flavour: str, limit_deg_s: float
) -> None:
    sim, client = await make_sim(flavour=flavour)
    await _flying_setpoints(sim, client, flavour)
    yaw0 = float(sim.fleet.yaw_rad[0])
    await _stream(sim, client, 0.5, mask=RATE_ONLY_VEL, yaw_rate=math.radians(40.0))
    turned = math.degrees((float(sim.fleet.yaw_rad[0]) - yaw0 + math.pi) % (2 * math.pi) - math.pi)
    assert 17.0 < turned < 23.0  # 40 deg/s for 0.5 s
    yaw0 = float(sim.fleet.yaw_rad[0])
    await _stream(sim, client, 0.3, mask=RATE_ONLY_VEL, yaw_rate=math.radians(400.0))
    turned = math.degrees((float(sim.fleet.yaw_rad[0]) - yaw0 + math.pi) % (2 * math.pi) - math.pi)
    assert turned == pytest.approx(limit_deg_s * 0.3, rel=0.1)


async def test_px4_body_frame_position_is_invalid_and_force_with_acceleration_rejected(
    make_sim: Factory,
) -> None:
    sim, client = await make_sim(flavour="px4")
    await _flying_setpoints(sim, client, "px4")
    ap = sim.by_system_id[1]
    before = ap.rejected_setpoints
    _sp(client, 1, POS_ONLY, mavlink.MAV_FRAME_BODY_NED, pos=(5.0, 0.0, 0.0))
    _sp(client, 1, ACC_ONLY | FORCE, acc=(1.0, 0.0, 0.0))
    await sim.advance(0.1)
    assert ap.rejected_setpoints == before + 2


async def test_ardupilot_stops_on_an_unusable_setpoint_and_ignores_them_outside_guided(
    make_sim: Factory,
) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await _flying_setpoints(sim, client, "ardupilot")
    await _stream(sim, client, 1.5, mask=VEL_ONLY, vel=(2.0, 0.0, 0.0))
    assert sim.truth(1).velocity_ned_m_s[0] > 1.5
    _sp(client, 1, POS_ACC, pos=(50.0, 0.0, -5.0), acc=(1.0, 0.0, 0.0))  # no such combination: stop
    await sim.advance(1.5)
    assert np.linalg.norm(sim.truth(1).velocity_ned_m_s) < 0.2
    await _stream(sim, client, 1.0, mask=VEL_ONLY, vel=(2.0, 0.0, 0.0))
    _sp(
        client, 1, VEL_ONLY, frame=mavlink.MAV_FRAME_LOCAL_FRD, vel=(2.0, 0.0, 0.0)
    )  # a frame it has not: stop
    await sim.advance(1.5)
    assert np.linalg.norm(sim.truth(1).velocity_ned_m_s) < 0.2
    assert await client.command_ack(sim, 1, 176, 1, 5) == 0  # LOITER
    here = np.array(sim.truth(1).position_ned_m)
    await _stream(sim, client, 1.0, mask=VEL_ONLY, vel=(2.0, 0.0, 0.0))
    assert np.linalg.norm(np.array(sim.truth(1).position_ned_m) - here) < 0.3  # not GUIDED: ignored
