"""Each flavour's identity and mode numbers, and COMMAND_ACK results, over real UDP."""

from __future__ import annotations

import pytest

from tests.sitl.client import NAN, stream_velocity
from tests.sitl.conftest import Factory

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
PX4_RTL = (4 << 16) | (5 << 24)


async def test_px4_heartbeat_identity_and_boot_mode(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await sim.advance(1.5)
    hb = client.last("HEARTBEAT", 1)
    assert (hb.autopilot, hb.type) == (12, 2)
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert hb.custom_mode == PX4_HOLD
    assert hb.system_status == 3  # STANDBY
    assert hb.get_srcComponent() == 1


async def test_ardupilot_heartbeat_identity_and_boot_mode(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await sim.advance(1.5)
    hb = client.last("HEARTBEAT", 1)
    assert (hb.autopilot, hb.type, hb.custom_mode) == (3, 2, 0)  # STABILIZE


async def test_px4_offboard_needs_one_setpoint_younger_than_com_of_loss_t(make_sim: Factory) -> None:
    # PX4 OffboardChecks::checkAndReport: the offboard signal is there while the last setpoint
    # is younger than COM_OF_LOSS_T (1 s); one is enough, none or a stale one is not.
    sim, client = await make_sim(flavour="px4")
    assert await client.command_ack(sim, 1, 176, 1, 6, 0) == TEMP_REJECTED
    client.velocity(1, 0, 0, 0)  # a single setpoint
    await sim.advance(0.1)
    assert await client.command_ack(sim, 1, 176, 1, 6, 0) == ACCEPTED
    assert sim.truth(1).custom_mode == PX4_OFFBOARD
    assert await client.command_ack(sim, 1, 176, 1, 4, 3) == ACCEPTED  # back to AUTO.LOITER
    await sim.advance(1.2)  # the setpoint is now older than COM_OF_LOSS_T
    assert await client.command_ack(sim, 1, 176, 1, 6, 0) == TEMP_REJECTED


async def test_a_stricter_stream_requirement_can_be_configured(make_sim: Factory) -> None:
    from dataclasses import replace

    from sitl_sim.config import FailsafeConfig
    from tests.sitl.conftest import config

    sim, client = await make_sim(
        config(flavour="px4", failsafe=replace(FailsafeConfig(), px4_offboard_stream_s=1.0))
    )
    await stream_velocity(sim, client, 1, (0, 0, 0), 0.4)
    assert await client.command_ack(sim, 1, 176, 1, 6, 0) == TEMP_REJECTED  # streamed 0.4 s of 1 s
    await stream_velocity(sim, client, 1, (0, 0, 0), 0.8)
    assert await client.command_ack(sim, 1, 176, 1, 6, 0) == ACCEPTED


async def test_px4_mode_numbers_land_rtl_hold(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    from tests.sitl.client import fly_up

    await fly_up(sim, client, 1)
    assert sim.truth(1).custom_mode == PX4_HOLD  # PX4 holds after takeoff
    assert await client.command_ack(sim, 1, 176, 1 | 128, 4, 5) == ACCEPTED
    await sim.advance(1.1)
    assert client.last("HEARTBEAT", 1).custom_mode == PX4_RTL
    assert await client.command_ack(sim, 1, 176, 1 | 128, 4, 6) == ACCEPTED
    await sim.advance(1.1)
    assert client.last("HEARTBEAT", 1).custom_mode == PX4_LAND
    assert await client.command_ack(sim, 1, 176, 1, 99, 0) == DENIED  # no such main mode
    assert await client.command_ack(sim, 1, 176, 0, 4, 3) == DENIED  # custom flag missing


async def test_ardupilot_mode_numbers_guided_takeoff_semantics(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    assert await client.command_ack(sim, 1, 400, 1) == ACCEPTED
    # ArduPilot: takeoff only in GUIDED
    assert await client.command_ack(sim, 1, 22, 0, 0, 0, NAN, NAN, NAN, 6.0) == FAILED
    assert await client.command_ack(sim, 1, 176, 1, 4, 0) == ACCEPTED
    # param7 is metres above home
    assert await client.command_ack(sim, 1, 22, 0, 0, 0, NAN, NAN, NAN, 6.0) == ACCEPTED
    assert await sim.wait_until(lambda: sim.truth(1).position_ned_m[2] < -5.9, 20.0)
    await sim.advance(1.1)
    assert client.last("HEARTBEAT", 1).custom_mode == 4  # still GUIDED
    for mode in (9, 6, 5, 17):  # LAND, RTL, LOITER, BRAKE
        assert await client.command_ack(sim, 1, 176, 1, mode, 0) == ACCEPTED
        await sim.advance(1.1)
        assert client.last("HEARTBEAT", 1).custom_mode == mode
    assert await client.command_ack(sim, 1, 176, 1, 77, 0) == DENIED


async def test_px4_takeoff_param7_is_amsl(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    home_amsl = sim.config.home.alt_m
    assert await client.command_ack(sim, 1, 22, 0, 0, 0, NAN, NAN, NAN, home_amsl + 7) == ACCEPTED
    await sim.advance(1.0)
    # disarmed: PX4 takes the mode, and waits on the ground
    assert sim.truth(1).mode == "AUTO.TAKEOFF" and sim.truth(1).position_ned_m[2] == 0.0
    assert await client.command_ack(sim, 1, 400, 1) == ACCEPTED
    assert await sim.wait_until(lambda: sim.truth(1).position_ned_m[2] < -6.9, 20.0)
    await sim.advance(2.0)
    assert abs(sim.truth(1).position_ned_m[2] + 7.0) < 0.2


async def test_command_results(make_sim: Factory) -> None:
    sim, client = await make_sim()
    assert await client.command_ack(sim, 1, 31000, 0) == UNSUPPORTED  # unknown command
    assert await client.command_ack(sim, 1, 400, 0) == ACCEPTED  # disarm while disarmed
    assert await client.command_ack(sim, 1, 400, NAN) == DENIED
    assert await client.command_ack(sim, 1, 512, 148) == ACCEPTED  # AUTOPILOT_VERSION
    assert await client.command_ack(sim, 1, 512, 242) == ACCEPTED  # HOME_POSITION
    assert await client.command_ack(sim, 1, 512, 9999) == UNSUPPORTED
    await sim.advance(0.1)
    av = client.last("AUTOPILOT_VERSION", 1)
    assert av is not None and av.capabilities & 0x2000  # MAVLINK2
    assert client.last("HOME_POSITION", 1) is not None
    # in the air, disarm is denied unless forced
    from tests.sitl.client import fly_up

    await fly_up(sim, client, 1)
    assert await client.command_ack(sim, 1, 400, 0) == DENIED
    assert sim.truth(1).armed


async def test_set_message_interval_changes_rate(make_sim: Factory) -> None:
    sim, client = await make_sim(position_rate_hz=10.0)
    await sim.advance(1.0)
    n0 = len(client.of_type("LOCAL_POSITION_NED"))
    assert await client.command_ack(sim, 1, 511, 32, 20_000) == ACCEPTED  # 50 Hz
    start = len(client.of_type("LOCAL_POSITION_NED"))
    await sim.advance(2.0)
    fast = len(client.of_type("LOCAL_POSITION_NED")) - start
    assert 8 <= n0 <= 13
    assert 95 <= fast <= 105
    assert await client.command_ack(sim, 1, 511, 32, -1) == ACCEPTED  # off
    start = len(client.of_type("LOCAL_POSITION_NED"))
    await sim.advance(1.0)
    assert len(client.of_type("LOCAL_POSITION_NED")) - start <= 1
    assert await client.command_ack(sim, 1, 511, 9999, 1000) == UNSUPPORTED


async def test_set_mode_message_and_command_int(make_sim: Factory) -> None:
    from pymavlink.dialects.v20 import common as mavlink

    sim, client = await make_sim(flavour="ardupilot")
    client.send(mavlink.MAVLink_set_mode_message(1, 1, 5))  # LOITER via the SET_MODE message
    await sim.advance(1.2)
    assert client.last("HEARTBEAT", 1).custom_mode == 5
    client.send(mavlink.MAVLink_set_mode_message(2, 1, 9))  # addressed to someone else
    await sim.advance(1.2)
    assert client.last("HEARTBEAT", 1).custom_mode == 5
    # DO_SET_MODE as COMMAND_INT, and REQUEST_AUTOPILOT_CAPABILITIES
    before = len(client.messages)
    client.send(mavlink.MAVLink_command_int_message(1, 1, 0, 176, 0, 0, 1, 4, 0, 0, 0, 0, 0))
    client.command(1, 520, 1)
    await sim.advance(1.2)
    acks = {m.command: m.result for m in client.messages[before:] if m.get_type() == "COMMAND_ACK"}
    assert acks == {176: ACCEPTED, 520: ACCEPTED}
    assert client.last("HEARTBEAT", 1).custom_mode == 4
    assert any(m.get_type() == "AUTOPILOT_VERSION" for m in client.messages[before:])


async def test_ardupilot_parameters_are_cast(make_sim: Factory) -> None:
    from pymavlink.dialects.v20 import common as mavlink

    sim, client = await make_sim(flavour="ardupilot")
    client.send(mavlink.MAVLink_param_request_read_message(1, 1, b"SYSID_THISMAV", -1))
    client.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", 1))  # by index: GUID_TIMEOUT
    await sim.advance(0.2)
    got = {m.param_id: m.param_value for m in client.of_type("PARAM_VALUE", 1)}
    assert got == {"SYSID_THISMAV": 1.0, "GUID_TIMEOUT": 3.0}


async def test_request_data_stream_sets_group_rates(make_sim: Factory) -> None:
    from pymavlink.dialects.v20 import common as mavlink

    sim, client = await make_sim(flavour="ardupilot", position_rate_hz=10.0)
    client.send(mavlink.MAVLink_request_data_stream_message(1, 1, 6, 25, 1))  # POSITION at 25 Hz
    await sim.advance(0.2)
    start = len(client.of_type("GLOBAL_POSITION_INT", 1))
    await sim.advance(2.0)
    assert 45 <= len(client.of_type("GLOBAL_POSITION_INT", 1)) - start <= 55
    client.send(mavlink.MAVLink_request_data_stream_message(1, 1, 6, 0, 0))  # stop
    await sim.advance(0.2)
    start = len(client.of_type("GLOBAL_POSITION_INT", 1))
    await sim.advance(1.0)
    assert len(client.of_type("GLOBAL_POSITION_INT", 1)) - start == 0


@pytest.mark.parametrize(
    ("flavour", "land_mode", "disarm_after_s"), [("px4", "AUTO.LAND", 3.0), ("ardupilot", "LAND", 1.0)]
)
async def test_land_detector_then_auto_disarm_and_the_vehicle_stays_in_its_land_mode(
    make_sim: Factory, flavour: str, land_mode: str, disarm_after_s: float
) -> None:
    # Land detector 1 s (PX4 LNDMC_TRIG_TIME, ArduPilot LAND_DETECTOR_TRIGGER_SEC); PX4 then
    # disarms after COM_DISARM_LAND = 2 s (Commander::handleAutoDisarm), ArduPilot's LAND at
    # once; neither changes mode.
    from tests.sitl.client import fly_up

    sim, client = await make_sim(flavour=flavour)
    await fly_up(sim, client, 1, alt_m=3.0)
    assert await client.command_ack(sim, 1, 21) == ACCEPTED  # NAV_LAND
    assert await sim.wait_until(lambda: sim.fleet.on_ground[0], 20.0)
    touchdown = sim.time_s
    assert sim.truth(1).armed and sim.truth(1).landed_state == 4  # LANDING: not detected yet
    assert await sim.wait_until(lambda: sim.truth(1).landed_state == 1, 3.0)  # ON_GROUND
    assert 0.9 < sim.time_s - touchdown < 1.2
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 5.0)
    assert disarm_after_s - 0.1 < sim.time_s - touchdown < disarm_after_s + 0.2
    await sim.advance(1.0)
    assert sim.truth(1).mode == land_mode
    assert await client.command_ack(sim, 1, 400, 1) == DENIED  # not armable in its land mode
