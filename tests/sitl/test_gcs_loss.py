"""Ground-station loss: PX4 data link loss (COM_DL_LOSS_T -> NAV_DLL_ACT after COM_FAIL_ACT_T
in Hold) and ArduPilot's GCS failsafe (FS_GCS_TIMEOUT -> FS_GCS_ENABLE), and the parameters
that report them. The test client plays a ground station that answers every vehicle
heartbeat with its own; ``auto_heartbeat = False`` is the ground station dying."""

from __future__ import annotations

import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.config import FailsafeConfig, PortsConfig, SimConfig, VehicleConfig, config_from_dict
from swarmctl.errors import MissionError
from tests.sitl.client import MavClient, fly_up, stream_velocity
from tests.sitl.conftest import Factory, config

PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_RTL = (4 << 16) | (5 << 24)
PX4_LAND = (4 << 16) | (6 << 24)
GUIDED, RTL, LAND, LOITER = 4, 6, 9, 5


def _last_heartbeat(client: MavClient) -> None:
    """The ground station's last heartbeat, now; then it falls silent."""
    client.auto_heartbeat = False
    client.heartbeat()


async def _px4_offboard(sim, client) -> None:
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (1.0, 0.0, 0.0), 1.2)
    assert await client.command_ack(sim, 1, 176, 129, 6, 0) == 0
    assert sim.truth(1).custom_mode == PX4_OFFBOARD


async def test_ardupilot_gcs_failsafe_lands_after_fs_gcs_timeout(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (0.0, 1.0, 0.0), 3.0)
    assert sim.truth(1).custom_mode == GUIDED
    _last_heartbeat(client)  # the ground station dies; setpoints are no heartbeat
    await stream_velocity(sim, client, 1, (0.0, 1.0, 0.0), 1.8)
    assert sim.truth(1).custom_mode == GUIDED  # FS_GCS_TIMEOUT = 2 s not yet over
    await stream_velocity(sim, client, 1, (0.0, 1.0, 0.0), 0.5)
    assert sim.truth(1).custom_mode == LAND
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 30.0)
    assert sim.truth(1).position_ned_m[2] == 0.0 and not sim.truth(1).crashed
    texts = [m.text for m in client.of_type("STATUSTEXT", 1)]
    assert any("ground station lost" in t for t in texts)


async def test_ardupilot_gcs_failsafe_action_and_timeout_are_configurable(make_sim: Factory) -> None:
    fs = FailsafeConfig(ardupilot_gcs_failsafe="rtl", ardupilot_gcs_timeout_s=4.0)
    sim, client = await make_sim(config(flavour="ardupilot", failsafe=fs))
    await fly_up(sim, client, 1)
    _last_heartbeat(client)
    await sim.advance(3.8)
    assert sim.truth(1).custom_mode == GUIDED
    await sim.advance(0.5)
    assert sim.truth(1).custom_mode == RTL


async def test_ardupilot_without_gcs_failsafe_hovers_in_guided(make_sim: Factory) -> None:
    fs = FailsafeConfig(ardupilot_gcs_failsafe="disabled")
    sim, client = await make_sim(config(flavour="ardupilot", failsafe=fs))
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (0.0, 2.0, 0.0), 1.0)
    client.auto_heartbeat = False
    await sim.advance(10.0)  # GUID_TIMEOUT stops it; nothing lands it
    t = sim.truth(1)
    assert t.custom_mode == GUIDED and t.armed and -t.position_ned_m[2] > 4.0
    assert abs(t.velocity_ned_m_s[1]) < 0.2


async def test_ardupilot_counts_only_sysid_mygcs_heartbeats(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    client.auto_heartbeat = False
    other = await MavClient(system_id=250).open(sim.vehicle_ports[0])
    try:
        for _ in range(30):  # another ground station keeps beating: not SYSID_MYGCS (255)
            other.heartbeat()
            await sim.advance(0.1)
    finally:
        other.close()
    assert sim.truth(1).custom_mode == LAND


async def test_ardupilot_gcs_failsafe_carries_on_in_a_pilot_mode(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    assert await client.command_ack(sim, 1, 176, 129, LOITER, 0) == 0
    client.auto_heartbeat = False
    await sim.advance(5.0)  # FS_OPTIONS bit 4 (ArduPilot's default): pilot-flown modes continue
    assert sim.truth(1).custom_mode == LOITER and sim.truth(1).armed


async def test_ardupilot_never_connected_ground_station_triggers_nothing(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1)
    sim.by_system_id[1].gcs_heard_s = None  # as if no SYSID_MYGCS heartbeat was ever heard
    client.auto_heartbeat = False
    await sim.advance(5.0)
    assert sim.truth(1).custom_mode == GUIDED


async def test_px4_data_link_loss_holds_then_returns(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await _px4_offboard(sim, client)
    _last_heartbeat(client)
    # Setpoints keep flowing (offboard is fine); only the GCS heartbeat is gone.
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 9.5)
    assert sim.truth(1).custom_mode == PX4_OFFBOARD
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 1.0)  # past COM_DL_LOSS_T = 10 s
    assert sim.truth(1).custom_mode == PX4_HOLD  # COM_FAIL_ACT_T = 5 s in Hold first
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 4.0)
    assert sim.truth(1).custom_mode == PX4_HOLD
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 1.2)
    assert sim.truth(1).custom_mode == PX4_RTL  # NAV_DLL_ACT = 2
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 60.0)


async def test_px4_data_link_loss_land_without_delay(make_sim: Factory) -> None:
    fs = FailsafeConfig(px4_dl_loss_s=5, px4_dl_loss_action="land", px4_fail_act_s=0.0)
    sim, client = await make_sim(config(flavour="px4", failsafe=fs))
    await _px4_offboard(sim, client)
    _last_heartbeat(client)
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 4.5)
    assert sim.truth(1).custom_mode == PX4_OFFBOARD
    await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 1.0)
    assert sim.truth(1).custom_mode == PX4_LAND


async def test_px4_data_link_loss_follows_offboard_hold(make_sim: Factory) -> None:
    # COM_OBL_RC_ACT = Hold: the offboard loss holds; the data link loss returns it later.
    fs = FailsafeConfig(px4_offboard_loss_action="hold", px4_fail_act_s=0.0)
    sim, client = await make_sim(config(flavour="px4", failsafe=fs))
    await _px4_offboard(sim, client)
    _last_heartbeat(client)  # setpoints and heartbeats both stop
    await sim.advance(1.5)
    assert sim.truth(1).custom_mode == PX4_HOLD
    await sim.advance(9.0)
    assert sim.truth(1).custom_mode == PX4_RTL


async def test_px4_dll_except_offboard_and_disabled(make_sim: Factory) -> None:
    fs = FailsafeConfig(px4_offboard_loss_action="hold", px4_dll_except=4)
    sim, client = await make_sim(config(flavour="px4", failsafe=fs))
    await _px4_offboard(sim, client)
    client.auto_heartbeat = False
    await sim.advance(30.0)  # intended mode is still OFFBOARD: excepted, hovers on
    assert sim.truth(1).custom_mode == PX4_HOLD and sim.truth(1).armed


async def test_px4_counts_only_gcs_type_heartbeats_and_regains(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    await _px4_offboard(sim, client)
    _last_heartbeat(client)
    onboard = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)  # MAV_TYPE_ONBOARD_CONTROLLER
    for _ in range(105):
        client.send(onboard)
        client.velocity(1, 0.0, 0.0, 0.0)
        await sim.advance(0.1)
    assert sim.truth(1).custom_mode == PX4_HOLD
    client.auto_heartbeat = True
    await sim.advance(1.5)
    assert any("regained" in m.text for m in client.of_type("STATUSTEXT", 1))
    # the action stays until a mode change (ClearCondition::OnModeChangeOrDisarm)
    assert sim.truth(1).custom_mode in (PX4_HOLD, PX4_RTL)


async def test_failsafe_parameters_report_the_configuration(make_sim: Factory) -> None:
    fs = FailsafeConfig(
        px4_dl_loss_s=7, px4_dl_loss_action="land", px4_fail_act_s=2.5, px4_dll_except=4,
        ardupilot_gcs_failsafe="rtl", ardupilot_gcs_timeout_s=3.0, ardupilot_gcs_system_id=200,
    )  # fmt: skip
    vehicles = (VehicleConfig(1, "px4"), VehicleConfig(2, "ardupilot", (0.0, 10.0, 0.0)))
    cfg = SimConfig(vehicles=vehicles, ports=PortsConfig(base_port=0), failsafe=fs)
    sim, client = await make_sim(cfg)
    for sid, port in ((1, sim.vehicle_ports[0]), (2, sim.vehicle_ports[1])):
        client.send(mavlink.MAVLink_param_request_list_message(sid, 1), port=port)
    await sim.advance(1.0)  # (the replies reach the client one datagram per loop pass)
    px4 = {m.param_id: m for m in client.of_type("PARAM_VALUE", 1)}
    ap = {m.param_id: m for m in client.of_type("PARAM_VALUE", 2)}

    def bytewise(m: Any) -> int:
        assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
        return int(struct.unpack("<i", struct.pack("<f", m.param_value))[0])

    assert bytewise(px4["COM_DL_LOSS_T"]) == 7
    assert bytewise(px4["NAV_DLL_ACT"]) == 3
    assert bytewise(px4["COM_DLL_EXCEPT"]) == 4
    assert bytewise(px4["COM_OBL_RC_ACT"]) == 4  # the default: Land
    assert px4["COM_FAIL_ACT_T"].param_value == 2.5
    assert px4["COM_FAIL_ACT_T"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert ap["FS_GCS_ENABLE"].param_value == 1.0  # C cast
    assert ap["FS_GCS_ENABLE"].param_type == mavlink.MAV_PARAM_TYPE_INT8
    assert ap["FS_GCS_TIMEOUT"].param_value == 3.0
    assert ap["SYSID_MYGCS"].param_value == 200.0
    assert ap["SYSID_MYGCS"].param_type == mavlink.MAV_PARAM_TYPE_INT16


async def test_a_shared_link_carries_the_ground_station_heartbeat_to_every_vehicle(
    make_sim: Factory,
) -> None:
    sim, client = await make_sim(config(vehicles=3, flavour="ardupilot"), shared=True)
    client.heartbeat()
    await sim.advance(0.5)
    assert all(ap.gcs_heard_s is not None for ap in sim.autopilots)


def test_the_failsafe_settings_come_from_the_yaml_config() -> None:
    cfg = config_from_dict(
        {
            "vehicles": {"count": 1},
            "failsafe": {
                "px4_offboard_loss_action": "hold", "px4_dl_loss_s": 6, "px4_dl_loss_action": "disabled",
                "px4_fail_act_s": 0, "px4_dll_except": 6, "ardupilot_gcs_failsafe": "disabled",
                "ardupilot_gcs_timeout_s": 5, "ardupilot_gcs_system_id": 250,
            },
        }
    )  # fmt: skip
    fs = cfg.failsafe
    assert (fs.px4_offboard_loss_action, fs.px4_dl_loss_s, fs.px4_dl_loss_action) == ("hold", 6, "disabled")
    assert (fs.px4_fail_act_s, fs.px4_dll_except) == (0.0, 6)
    assert (fs.ardupilot_gcs_failsafe, fs.ardupilot_gcs_timeout_s, fs.ardupilot_gcs_system_id) == (
        "disabled", 5.0, 250,
    )  # fmt: skip
    d = config_from_dict({"vehicles": {"count": 1}}).failsafe  # a vehicle prepared for swarmctl
    assert d.px4_offboard_loss_action == "land" and d.px4_dl_loss_action == "rtl"
    assert d.ardupilot_gcs_failsafe == "land"
    assert d.ardupilot_gcs_timeout_s == 2.0 and d.px4_dl_loss_s == 10 and d.px4_fail_act_s == 5.0


@pytest.mark.parametrize(
    ("failsafe", "field"),
    [
        ({"px4_dl_loss_action": "terminate"}, "failsafe.px4_dl_loss_action"),
        ({"px4_dl_loss_s": 2.5}, "failsafe.px4_dl_loss_s"),
        ({"px4_dl_loss_s": 0}, "failsafe.px4_dl_loss_s"),
        ({"px4_dll_except": 32}, "failsafe.px4_dll_except"),
        ({"px4_fail_act_s": -1}, "failsafe.px4_fail_act_s"),
        ({"ardupilot_gcs_failsafe": "smartrtl"}, "failsafe.ardupilot_gcs_failsafe"),
        ({"ardupilot_gcs_timeout_s": 0}, "failsafe.ardupilot_gcs_timeout_s"),
        ({"ardupilot_gcs_system_id": 256}, "failsafe.ardupilot_gcs_system_id"),
    ],
)
def test_bad_failsafe_settings_name_the_field(failsafe: dict[str, Any], field: str) -> None:
    with pytest.raises(MissionError) as info:
        config_from_dict({"vehicles": {"count": 1}, "failsafe": failsafe})
    assert info.value.field == field, str(info.value)
