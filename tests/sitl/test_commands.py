"""Commands a ground station or MAVSDK uses, as PX4 and ArduPilot answer them: GET_MESSAGE_INTERVAL,
DO_SET_HOME, DO_REPOSITION (MAVSDK goto_location); real UDP, unpaced simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.frames import geodetic_from_ned
from tests.sitl.client import NAN, fly_up
from tests.sitl.conftest import Factory

ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3
GET_MESSAGE_INTERVAL, SET_MESSAGE_INTERVAL, DO_SET_HOME, DO_REPOSITION = 510, 511, 179, 192


async def _command_int(
    sim,
    client,
    command: int,
    p1: float,
    p2: float,
    lat: float,
    lon: float,
    alt: float,
    frame: int = mavlink.MAV_FRAME_GLOBAL_INT,
) -> int:
    """A COMMAND_INT (as MAVSDK sends location commands: degE7, no float32 rounding) and its ACK."""
    before = len(client.messages)
    client.send(mavlink.MAVLink_command_int_message(1, 1, frame, command, 0, 0, p1, p2, 0, NAN,
                                                    round(lat * 1e7), round(lon * 1e7), alt))  # fmt: skip
    for _ in range(200):
        await sim.advance(sim.dt_s)
        for m in client.messages[before:]:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return int(m.result)
    raise AssertionError(f"no COMMAND_ACK for {command}")


def _near(sim, target: list[float], tol_m: float = 0.5) -> bool:
    return float(np.linalg.norm(np.subtract(sim.truth(1).position_ned_m, target))) < tol_m


def _interval(client, since: int, msgid: int) -> int | None:
    got = [m.interval_us for m in client.messages[since:] if m.get_type() == "MESSAGE_INTERVAL"
           and m.message_id == msgid]  # fmt: skip
    return got[-1] if got else None


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_get_message_interval_reports_streams_disabled_and_unknown(
    make_sim: Factory, flavour: str
) -> None:
    sim, client = await make_sim(flavour=flavour, position_rate_hz=10.0)
    before = len(client.messages)
    assert await client.command_ack(sim, 1, GET_MESSAGE_INTERVAL, 32) == ACCEPTED  # LOCAL_POSITION_NED
    assert _interval(client, before, 32) == 100_000
    assert await client.command_ack(sim, 1, SET_MESSAGE_INTERVAL, 32, -1) == ACCEPTED  # stop it
    assert await client.command_ack(sim, 1, GET_MESSAGE_INTERVAL, 32) == ACCEPTED
    assert _interval(client, before, 32) == -1
    assert (
        await client.command_ack(sim, 1, GET_MESSAGE_INTERVAL, 148) == ACCEPTED
    )  # AUTOPILOT_VERSION: on request
    assert _interval(client, before, 148) == -1
    assert await client.command_ack(sim, 1, GET_MESSAGE_INTERVAL, 12_000) == ACCEPTED  # never sent here
    assert _interval(client, before, 12_000) == 0
    assert await client.command_ack(sim, 1, GET_MESSAGE_INTERVAL, NAN) == DENIED


async def test_set_home_to_here_or_to_a_location(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await fly_up(sim, client, 1, alt_m=4.0)
    ap = sim.by_system_id[1]
    assert await client.command_ack(sim, 1, DO_SET_HOME, 1) == ACCEPTED
    assert np.allclose(ap.home_world, sim.truth(1).position_ned_m, atol=0.2)
    home = sim.config.home
    lat, lon, alt = geodetic_from_ned(np.array([30.0, -20.0, 0.0]), home)
    before = len(client.messages)
    assert (
        await client.command_ack(sim, 1, DO_SET_HOME, 0, 0, 0, 0, float(lat), float(lon), float(alt))
        == ACCEPTED
    )
    assert np.allclose(ap.home_world, [30.0, -20.0, 0.0], atol=0.5)  # COMMAND_LONG: float32 degrees
    await sim.advance(0.1)
    assert any(m.get_type() == "HOME_POSITION" for m in client.messages[before:])
    assert await client.command_ack(sim, 1, DO_SET_HOME, 0, 0, 0, 0, 95.0, 0.0, 500.0) == DENIED


async def test_px4_reposition_needs_the_change_mode_flag_and_holds_at_the_target(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await fly_up(sim, client, 1, alt_m=5.0)
    home = sim.config.home
    lat, lon, alt = geodetic_from_ned(np.array([20.0, 10.0, -8.0]), home)
    args = (float(lat), float(lon), float(alt))
    assert await client.command_ack(sim, 1, DO_REPOSITION, -1, 0, 0, NAN, *args) == UNSUPPORTED  # no flag
    assert await client.command_ack(sim, 1, DO_REPOSITION, -1, 3, 0, NAN, *args) == UNSUPPORTED  # unknown bit
    assert await _command_int(sim, client, DO_REPOSITION, 2.0, 1, *args) == ACCEPTED
    assert sim.truth(1).mode == "AUTO.LOITER"
    await sim.advance(4.0)
    speed = float(np.linalg.norm(sim.truth(1).velocity_ned_m_s[:2]))
    assert speed < 2.2  # the ground speed asked for
    assert await sim.wait_until(lambda: _near(sim, [20.0, 10.0, -8.0]), 40.0)
    assert sim.truth(1).mode == "AUTO.LOITER"


async def test_ardupilot_reposition_switches_to_guided_only_with_the_flag(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1, alt_m=5.0)
    assert await client.command_ack(sim, 1, 176, 1, 5) == ACCEPTED  # LOITER
    home = sim.config.home
    lat, lon, alt = geodetic_from_ned(np.array([-15.0, 5.0, -6.0]), home)
    args = (float(lat), float(lon), float(alt))
    no_flag = await client.command_ack(sim, 1, DO_REPOSITION, -1, 0, 0, NAN, *args)
    assert no_flag == DENIED  # not in GUIDED and not asked to change mode
    assert await client.command_ack(sim, 1, DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, math.nan) == DENIED
    assert await _command_int(sim, client, DO_REPOSITION, -1, 1, *args) == ACCEPTED
    assert sim.truth(1).mode == "GUIDED"
    assert await sim.wait_until(lambda: _near(sim, [-15.0, 5.0, -6.0]), 40.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_ping_system_time_and_altitude_as_each_autopilot_sends_them(
    make_sim: Factory, flavour: str
) -> None:
    import time

    sim, client = await make_sim(flavour=flavour)
    await fly_up(sim, client, 1, alt_m=4.0)
    before = len(client.messages)
    client.send(mavlink.MAVLink_ping_message(123_456, 7, 0, 0))  # a ping request
    await sim.advance(1.1)
    pings = [m for m in client.messages[before:] if m.get_type() == "PING"]
    if flavour == "px4":  # MavlinkReceiver::handle_message_ping answers the asker
        assert [(p.time_usec, p.seq, p.target_system, p.target_component) for p in pings] == [
            (123_456, 7, 255, 190)
        ]
    else:
        assert pings == []
    times = [m for m in client.messages[before:] if m.get_type() == "SYSTEM_TIME"]
    assert times and abs(times[-1].time_unix_usec / 1e6 - time.time()) < 5.0
    alts = [m for m in client.messages[before:] if m.get_type() == "ALTITUDE"]
    if flavour == "px4":
        assert alts and abs(alts[-1].altitude_relative - 4.0) < 0.4
        assert abs(alts[-1].altitude_amsl - sim.config.home.alt_m - alts[-1].altitude_relative) < 1e-3
    else:
        assert alts == []
        assert await client.command_ack(sim, 1, SET_MESSAGE_INTERVAL, 141, 100_000) == UNSUPPORTED


async def test_ardupilot_condition_yaw_turns_at_most_the_slew_limit_px4_unsupported(
    make_sim: Factory,
) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1, alt_m=4.0)
    assert await client.command_ack(sim, 1, 115, 90.0, 30.0, 1, 0) == ACCEPTED  # east at 30 deg/s
    await sim.advance(1.0)
    assert 25.0 < math.degrees(sim.fleet.yaw_rad[0]) < 35.0
    await sim.advance(3.0)
    assert abs(math.degrees(sim.fleet.yaw_rad[0]) - 90.0) < 0.5
    assert await client.command_ack(sim, 1, 115, 400.0, 0, 1, 0) == DENIED
    sim2, client2 = await make_sim(flavour="px4")
    assert await client2.command_ack(sim2, 1, 115, 90.0, 30.0, 1, 0) == UNSUPPORTED


async def test_px4_sends_odometry_when_asked_ardupilot_refuses(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await fly_up(sim, client, 1, alt_m=4.0)
    await sim.advance(1.0)
    assert not any(m.get_type() == "ODOMETRY" for m in client.messages)  # off on a GCS link
    assert await client.command_ack(sim, 1, SET_MESSAGE_INTERVAL, 331, 100_000) == ACCEPTED
    await sim.advance(1.0)
    odo = client.last("ODOMETRY", 1)
    assert odo is not None and (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, 12)
    lpn = client.last("LOCAL_POSITION_NED", 1)
    assert abs(odo.z - lpn.z) < 0.2 and math.isnan(odo.pose_covariance[0])
    sim2, client2 = await make_sim(flavour="ardupilot")
    assert await client2.command_ack(sim2, 1, SET_MESSAGE_INTERVAL, 331, 100_000) == UNSUPPORTED
