"""Failsafes and automatic phases: offboard loss (PX4), guided timeout (ArduPilot),
pre-flight auto-disarm, landing ends disarmed, RTL, geofence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sitl_sim.config import FailsafeConfig
from tests.sitl.client import fly_up, stream_velocity
from tests.sitl.conftest import Factory, config

PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)


async def _offboard(sim, client) -> None:
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (2.0, 0.0, 0.0), 1.2)
    assert await client.command_ack(sim, 1, 176, 129, 6, 0) == 0
    await stream_velocity(sim, client, 1, (2.0, 0.0, 0.0), 2.0)
    assert sim.truth(1).custom_mode == PX4_OFFBOARD
    assert sim.truth(1).velocity_ned_m_s[0] > 1.8


async def test_px4_offboard_loss_lands_after_one_second_by_default(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await _offboard(sim, client)
    await sim.advance(0.8)
    assert sim.truth(1).custom_mode == PX4_OFFBOARD  # not yet
    await sim.advance(0.4)
    assert sim.truth(1).custom_mode == PX4_LAND
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 30.0)
    assert sim.truth(1).position_ned_m[2] == 0.0
    texts = [m.text for m in client.of_type("STATUSTEXT", 1)]
    assert any("offboard" in t.lower() for t in texts)


async def test_px4_offboard_loss_action_is_configurable(make_sim: Factory) -> None:
    cfg = config(flavour="px4", failsafe=FailsafeConfig(px4_offboard_loss_action="hold"))
    sim, client = await make_sim(cfg)
    await _offboard(sim, client)
    await sim.advance(1.2)
    assert sim.truth(1).custom_mode == PX4_HOLD
    await sim.advance(3.0)
    speed = np.linalg.norm(sim.truth(1).velocity_ned_m_s)
    assert speed < 0.2 and sim.truth(1).armed


async def test_ardupilot_guided_velocity_times_out_after_three_seconds(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (0.0, 3.0, 0.0), 2.0)
    assert sim.truth(1).velocity_ned_m_s[1] > 2.5
    await sim.advance(2.5)
    assert sim.truth(1).velocity_ned_m_s[1] > 2.5  # still going at 2.5 s
    await sim.advance(2.5)
    t = sim.truth(1)
    assert abs(t.velocity_ned_m_s[1]) < 0.3  # stopped
    assert t.custom_mode == 4 and t.armed  # and stays in GUIDED


async def test_armed_on_ground_disarms_after_ten_seconds(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    assert await client.command_ack(sim, 1, 400, 1) == 0
    await sim.advance(9.0)
    assert sim.truth(1).armed
    await sim.advance(1.5)
    assert not sim.truth(1).armed


async def test_land_ends_disarmed_on_the_ground(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    assert await client.command_ack(sim, 1, 21, 0, 0, 0, 0, 0, 0, 0) == 0
    await sim.advance(0.5)
    assert client.last("EXTENDED_SYS_STATE", 1).landed_state == 4  # LANDING
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 20.0)
    await sim.advance(1.0)
    assert sim.truth(1).position_ned_m[2] == 0.0
    assert client.last("EXTENDED_SYS_STATE", 1).landed_state == 1  # ON_GROUND


async def test_rtl_climbs_returns_home_and_lands(make_sim: Factory) -> None:
    cfg = config(flavour="px4", failsafe=FailsafeConfig(rtl_alt_m=8.0))
    sim, client = await make_sim(cfg)
    await _offboard(sim, client)
    await stream_velocity(sim, client, 1, (3.0, 3.0, 0.0), 4.0)
    away = sim.truth(1).position_ned_m
    assert np.hypot(away[0], away[1]) > 10
    assert await client.command_ack(sim, 1, 20) == 0
    assert await sim.wait_until(lambda: sim.truth(1).position_ned_m[2] < -7.8, 10.0)
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 60.0)
    home = sim.truth(1).position_ned_m
    assert np.hypot(home[0], home[1]) < 1.0 and home[2] == 0.0


async def test_geofence_breach_triggers_rtl(make_sim: Factory) -> None:
    fs = FailsafeConfig(geofence_radius_m=15.0, geofence_action="rtl")
    sim, client = await make_sim(replace(config(flavour="px4"), failsafe=fs))
    await _offboard(sim, client)
    await stream_velocity(sim, client, 1, (4.0, 0.0, 0.0), 6.0)
    assert sim.truth(1).mode == "AUTO.RTL"
    assert any("Geofence" in m.text for m in client.of_type("STATUSTEXT", 1))
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 60.0)
    assert np.hypot(*sim.truth(1).position_ned_m[:2]) < 1.0
