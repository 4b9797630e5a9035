"""The parameter store over real UDP: sets are taken as PX4 and ArduPilot take them, the
behaviour follows, unknown names get each autopilot's answer; MAVLink FTP is refused at once."""

from __future__ import annotations

import math
import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from tests.sitl.client import NAN, fly_up
from tests.sitl.conftest import Factory, config

REAL32, INT32, INT16, INT8 = 9, 6, 4, 2


def _bits(i: int) -> float:
    """An int32 carried bytewise in the float field (PX4)."""
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


def _int(f: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", f))[0])


def _answers(client, since: int, kind: str) -> list[Any]:
    return [m for m in client.messages[since:] if m.get_type() == kind]


async def test_px4_set_is_stored_answered_at_its_index_and_read_back(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=2, flavour="px4"))
    p2 = sim.vehicle_ports[1]
    client.send(mavlink.MAVLink_param_request_list_message(2, 1), port=p2)
    count = len(sim.by_system_id[2].params)
    # the list goes out in one step; the last datagram reaches the client's socket a moment later
    assert await sim.wait_until(lambda: len(client.of_type("PARAM_VALUE", 2)) >= count, 1.0)
    listed = {m.param_id: m for m in client.of_type("PARAM_VALUE", 2)}
    assert {"MAV_SYS_ID", "COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "MPC_LAND_SPEED"} <= set(listed)
    assert len(listed) == listed["MAV_SYS_ID"].param_count
    assert _int(listed["MAV_SYS_ID"].param_value) == 2  # PX4 sends integers bytewise

    before = len(client.messages)
    client.send(mavlink.MAVLink_param_set_message(2, 1, b"COM_OF_LOSS_T", 5.0, REAL32), port=p2)
    client.send(mavlink.MAVLink_param_set_message(2, 1, b"NAV_DLL_ACT", _bits(3), INT32), port=p2)
    await sim.advance(0.2)
    got = {m.param_id: m for m in _answers(client, before, "PARAM_VALUE")}
    assert got["COM_OF_LOSS_T"].param_value == 5.0
    assert got["COM_OF_LOSS_T"].param_index == listed["COM_OF_LOSS_T"].param_index
    assert _int(got["NAV_DLL_ACT"].param_value) == 3
    ap = sim.by_system_id[2]
    assert ap.profile.setpoint_timeout_s == 5.0  # the offboard loss timeout follows
    assert ap.fs.px4_dl_loss_action == "land"

    before = len(client.messages)
    client.send(mavlink.MAVLink_param_request_read_message(2, 1, b"COM_OF_LOSS_T", -1), port=p2)
    client.send(mavlink.MAVLink_param_request_list_message(2, 1), port=p2)
    await sim.advance(0.2)
    again = [m.param_value for m in _answers(client, before, "PARAM_VALUE") if m.param_id == "COM_OF_LOSS_T"]
    assert again == [5.0, 5.0]  # read and list agree with the set
    assert sim.by_system_id[1].fs.px4_offboard_loss_s == 1.0  # the other vehicle's store is its own


async def test_px4_unknown_names_get_param_error_and_mistyped_sets_no_answer(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    before = len(client.messages)
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, REAL32))
    client.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NOR_THIS_ONE", -1))
    client.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", 999))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DLL_ACT", 3.0, REAL32))  # an INT32 as REAL32
    await sim.advance(0.2)
    errors = _answers(client, before, "PARAM_ERROR")
    assert [(e.param_id, e.param_index, e.error) for e in errors] == [
        ("NO_SUCH_PARAM", -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST),
        ("NOR_THIS_ONE", -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST),
        ("", 999, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST),
    ]
    assert all((e.target_system, e.target_component) == (255, 190) for e in errors)  # the asker
    assert _answers(client, before, "PARAM_VALUE") == []
    assert sim.by_system_id[1].fs.px4_dl_loss_action == "rtl"  # unchanged


async def test_px4_takeoff_altitude_set_over_mavlink_is_flown(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.5, REAL32))
    await sim.advance(0.2)
    assert await client.command_ack(sim, 1, 400, 1) == 0
    assert await client.command_ack(sim, 1, 22, 0, 0, 0, NAN, NAN, NAN, NAN) == 0  # no altitude given
    assert await sim.wait_until(lambda: sim.by_system_id[1].behaviour.value == "hold", 20.0)
    await sim.advance(3.0)
    assert abs(-sim.truth(1).position_ned_m[2] - 7.5) < 0.3


async def test_ardupilot_casts_sets_answers_with_index_minus_one_and_flies_rtl_alt(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    before = len(client.messages)
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"RTL_ALT", 1499.995, INT32))  # cm: 1500 after + 0.01
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 300.0, INT8))  # clamped to 127
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", math.nan, REAL32))  # ignored
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, REAL32))  # no answer
    await sim.advance(0.2)
    got = [
        (m.param_id, m.param_value, m.param_type, m.param_index)
        for m in _answers(client, before, "PARAM_VALUE")
    ]
    assert got == [("RTL_ALT", 1500.0, INT32, 0xFFFF), ("FS_GCS_ENABLE", 127.0, INT8, 0xFFFF)]  # index -1
    assert _answers(client, before, "PARAM_ERROR") == []
    warnings = [m.text for m in _answers(client, before, "STATUSTEXT")]
    assert any("FS_GCS_ENABLE=127" in t and "not simulated" in t for t in warnings)
    ap = sim.by_system_id[1]
    assert ap.fs.ardupilot_gcs_failsafe == "land" and ap.fs.ardupilot_guided_timeout_s == 3.0

    await fly_up(sim, client, 1, alt_m=5.0)
    assert await client.command_ack(sim, 1, 20) == 0  # NAV_RETURN_TO_LAUNCH
    # climbs to the new RTL_ALT of 15 m (the old one was 10 m), no higher
    assert await sim.wait_until(lambda: -sim.truth(1).position_ned_m[2] > 14.7, 20.0)
    await sim.advance(1.0)
    assert -sim.truth(1).position_ned_m[2] < 15.3


async def test_ardupilot_land_speed_set_in_flight_changes_the_descent(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await fly_up(sim, client, 1, alt_m=10.0)
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"LAND_SPEED", 30.0, INT16))  # cm/s
    await sim.advance(0.2)
    assert await client.command_ack(sim, 1, 21) == 0  # NAV_LAND
    await sim.advance(2.0)
    z0 = sim.truth(1).position_ned_m[2]
    await sim.advance(2.0)
    rate = (sim.truth(1).position_ned_m[2] - z0) / 2.0
    assert 0.25 < rate < 0.35


async def test_ftp_requests_are_refused_at_once(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    path = b"@PARAM/param.pck"
    open_ro = [0x34, 0x12, 0, 4, len(path), 0, 0, 0, 0, 0, 0, 0, *path]  # seq 0x1234, OpenFileRO
    reset = [7, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0]  # seq 7, ResetSessions
    before = len(client.messages)
    for payload in (open_ro, reset):
        client.send(
            mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, payload + [0] * (251 - len(payload)))
        )
    await sim.advance(0.1)
    replies = [bytes(m.payload) for m in _answers(client, before, "FILE_TRANSFER_PROTOCOL")]
    assert len(replies) == 2
    nak, ack = replies
    assert (nak[0] | nak[1] << 8, nak[3], nak[4], nak[5], nak[12]) == (
        0x1235,
        129,
        1,
        4,
        10,
    )  # NAK FileNotFound
    assert (ack[0], ack[3], ack[5]) == (8, 128, 2)  # ACK of ResetSessions


async def test_parameters_kept_in_a_file_per_vehicle_come_back_next_run(make_sim: Factory, tmp_path) -> None:
    sim, client = await make_sim(config(vehicles=2, flavour="ardupilot", param_dir=tmp_path))
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"RTL_ALT", 2500.0, INT32))
    await sim.advance(0.2)
    saved = (tmp_path / "vehicle1.parm").read_text().splitlines()
    assert "RTL_ALT 2500" in saved and len(saved) == len(sim.by_system_id[1].params)
    (tmp_path / "vehicle2.parm").write_text("FS_GCS_ENABLE 1\nNOT_A_PARAM 3\nbroken\n")
    sim2, _client2 = await make_sim(config(vehicles=2, flavour="ardupilot", param_dir=tmp_path))
    assert sim2.by_system_id[1].params.value("RTL_ALT") == 2500.0
    assert sim2.by_system_id[1].fs.rtl_alt_m == 25.0  # and the behaviour follows from the start
    ap2 = sim2.by_system_id[2]
    assert ap2.fs.ardupilot_gcs_failsafe == "rtl"
    assert [w.split(": ", 1)[1] for w in ap2.params.load_warnings] == [
        "NOT_A_PARAM is not a parameter of this vehicle", "expected NAME VALUE"]  # fmt: skip
