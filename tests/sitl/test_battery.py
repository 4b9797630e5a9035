"""The battery failsafe per autopilot (sources in sitl_sim/battery.py), on a battery that
lasts 100 s so the levels come within a test."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from tests.sitl.client import fly_up
from tests.sitl.conftest import Factory, config

REAL32, INT32, INT8 = 9, 6, 2


def _int32(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


async def test_px4_warns_by_default_and_with_com_low_bat_act_3_returns_then_lands(make_sim: Factory) -> None:
    sim, client = await make_sim(config(flavour="px4", battery_flight_time_s=100.0))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_LOW_BAT_ACT", _int32(3), INT32))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_FAIL_ACT_T", 0.0, REAL32))
    await sim.advance(0.2)
    ap = sim.by_system_id[1]
    assert ap.fs.px4_low_bat_act == 3
    await fly_up(sim, client, 1, alt_m=5.0)
    assert await sim.wait_until(lambda: ap.battery.remaining < 0.15, 120.0)
    low = mavlink.MAV_BATTERY_CHARGE_STATE_LOW
    assert await sim.wait_until(lambda: client.last("BATTERY_STATUS", 1).charge_state == low, 3.0)  # 0.5 Hz
    assert sim.truth(1).mode == "AUTO.LOITER"  # low only warns
    assert await sim.wait_until(lambda: sim.truth(1).mode == "AUTO.RTL", 10.0)  # critical: 7 %
    assert 0.06 < ap.battery.remaining < 0.07
    texts = [m.text for m in client.messages if m.get_type() == "STATUSTEXT"]
    assert any("Low battery level" in t for t in texts) and any("Critical battery level" in t for t in texts)


async def test_px4_default_action_only_warns(make_sim: Factory) -> None:
    sim, client = await make_sim(config(flavour="px4", battery_flight_time_s=100.0))
    ap = sim.by_system_id[1]
    await fly_up(sim, client, 1, alt_m=5.0)
    assert await sim.wait_until(lambda: ap.battery.remaining < 0.04, 120.0)
    emergency = mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY
    assert await sim.wait_until(lambda: client.last("BATTERY_STATUS", 1).charge_state == emergency, 3.0)
    assert sim.truth(1).mode == "AUTO.LOITER"  # COM_LOW_BAT_ACT 0: warnings only


@pytest.mark.parametrize(("action", "mode"), [(2, "RTL"), (1, "LAND")])
async def test_ardupilot_low_mah_failsafe_takes_batt_fs_low_act(
    make_sim: Factory, action: int, mode: str
) -> None:
    sim, client = await make_sim(config(flavour="ardupilot", battery_flight_time_s=100.0))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"BATT_LOW_MAH", 2000.0, REAL32))  # of 3300
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"BATT_FS_LOW_ACT", float(action), INT8))
    await sim.advance(0.2)
    ap = sim.by_system_id[1]
    assert (
        ap.battery.level == 0
        and client.last("BATTERY_STATUS", 1).charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_OK
    )
    await fly_up(sim, client, 1, alt_m=5.0)
    assert await sim.wait_until(lambda: sim.truth(1).mode == mode, 60.0)
    assert 0.59 < ap.battery.remaining < 0.61  # 2000 / 3300 mAh left
    low = mavlink.MAV_BATTERY_CHARGE_STATE_LOW
    assert await sim.wait_until(lambda: client.last("BATTERY_STATUS", 1).charge_state == low, 3.0)


async def test_ardupilot_battery_failsafe_on_the_ground_disarms(make_sim: Factory) -> None:
    sim, client = await make_sim(config(flavour="ardupilot", battery_flight_time_s=100.0))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"BATT_LOW_MAH", 3290.0, REAL32))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"BATT_FS_LOW_ACT", 2.0, INT8))
    assert await client.command_ack(sim, 1, 176, 1, 4) == 0  # GUIDED
    assert await client.command_ack(sim, 1, 400, 1) == 0  # armed on the ground
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 5.0)  # Copter::should_disarm_on_failsafe
