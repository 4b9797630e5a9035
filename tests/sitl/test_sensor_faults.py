"""Arming checks and sensor failures: a GNSS that takes time to lock, a sensor that fails (or
never works), and the GNSS lost in flight."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.config import FaultConfig
from tests.sitl.client import fly_up
from tests.sitl.conftest import Factory, config

ACCEPTED, DENIED = 0, 2
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_no_arming_before_the_gnss_locks(make_sim: Factory, flavour: str) -> None:
    sim, client = await make_sim(config(flavour=flavour, gps_lock_s=3.0))
    await sim.advance(1.0)
    gps = client.last("GPS_RAW_INT", 1)
    assert gps.fix_type == mavlink.GPS_FIX_TYPE_NO_FIX and gps.satellites_visible == 0
    status = client.last("SYS_STATUS", 1)
    assert not status.onboard_control_sensors_health & (mavlink.MAV_SYS_STATUS_SENSOR_GPS | PREARM)
    assert await client.command_ack(sim, 1, 400, 1) == DENIED
    await sim.advance(2.5)
    assert client.last("GPS_RAW_INT", 1).fix_type == mavlink.GPS_FIX_TYPE_3D_FIX
    assert client.last("SYS_STATUS", 1).onboard_control_sensors_health & PREARM
    if flavour == "ardupilot":
        assert await client.command_ack(sim, 1, 176, 1, 4) == ACCEPTED  # GUIDED
    assert await client.command_ack(sim, 1, 400, 1) == ACCEPTED


async def test_a_vehicle_that_never_gets_healthy_cannot_arm(make_sim: Factory) -> None:
    sim, client = await make_sim(
        config(flavour="px4", faults=(FaultConfig("sensor_failure", 1, 0.0, sensor="mag"),))
    )
    await sim.advance(2.0)
    health = client.last("SYS_STATUS", 1).onboard_control_sensors_health
    assert not health & mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG and not health & PREARM
    before = len(client.messages)
    assert await client.command_ack(sim, 1, 400, 1) == DENIED
    texts = [m.text for m in client.messages[before:] if m.get_type() == "STATUSTEXT"]
    assert any("mag not healthy" in t for t in texts)
    assert await client.command_ack(sim, 1, 400, 1, 21196) == ACCEPTED  # forced, as PX4 allows


@pytest.mark.parametrize(("flavour", "land_mode"), [("px4", "AUTO.LAND"), ("ardupilot", "LAND")])
async def test_losing_the_gnss_in_flight_lands(make_sim: Factory, flavour: str, land_mode: str) -> None:
    sim, client = await make_sim(
        config(flavour=flavour, faults=(FaultConfig("sensor_failure", 1, 8.0, sensor="gps"),))
    )
    await fly_up(sim, client, 1, alt_m=5.0)
    assert sim.time_s < 8.0 and sim.truth(1).armed
    assert await sim.wait_until(lambda: sim.truth(1).mode == land_mode, 8.0)
    assert client.last("GPS_RAW_INT", 1) is not None
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 30.0)
    assert sim.truth(1).position_ned_m[2] == 0.0 and not sim.truth(1).crashed
    assert client.last("GPS_RAW_INT", 1).fix_type == mavlink.GPS_FIX_TYPE_NO_FIX


def test_the_config_file_takes_gps_lock_and_sensor_failures_and_names_a_bad_sensor() -> None:
    from sitl_sim.config import config_from_dict
    from swarmctl.errors import MissionError

    cfg = config_from_dict(
        {
            "vehicles": {"count": 1},
            "gps_lock_s": 4,
            "faults": [{"kind": "sensor_failure", "sensor": "baro", "at_s": 3}],
        }
    )
    assert cfg.gps_lock_s == 4.0 and cfg.faults[0].sensor == "baro" and cfg.faults[0].at_s == 3.0
    with pytest.raises(MissionError, match=r"faults\[0\]\.sensor"):
        config_from_dict(
            {"vehicles": {"count": 1}, "faults": [{"kind": "sensor_failure", "sensor": "lidar"}]}
        )
