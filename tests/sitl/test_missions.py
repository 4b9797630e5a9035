"""The mission protocol over real UDP (mission, fence and rally lists; upload, download, clear,
timeouts, refusals) and flying an uploaded mission in AUTO.MISSION (PX4) / AUTO (ArduPilot)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.frames import geodetic_from_ned
from tests.sitl.conftest import Factory

MISSION, FENCE, RALLY, ALL = 0, 1, 2, 255
GLOBAL_REL_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
TAKEOFF, WAYPOINT, LAND, RTL = 22, 16, 21, 20
ACCEPTED, FAILED, DENIED = 0, 4, 2


def _since(client, before: int, kind: str) -> list[Any]:
    return [m for m in client.messages[before:] if m.get_type() == kind]


def _item(
    sim,
    seq: int,
    command: int,
    north: float = 0.0,
    east: float = 0.0,
    alt: float = 0.0,
    mission_type: int = MISSION,
    p2: float = 0.0,
) -> mavlink.MAVLink_mission_item_int_message:
    lat, lon, _ = geodetic_from_ned(np.array([north, east, 0.0]), sim.config.home)
    x, y = round(float(lat) * 1e7), round(float(lon) * 1e7)
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, GLOBAL_REL_INT, command, 0, 1, 0.0, p2, 0.0, 0.0, x, y, alt, mission_type
    )


async def _upload(sim, client, items: list[Any], mission_type: int = MISSION) -> int:
    """Answer the vehicle's requests with ``items``; the MISSION_ACK result."""
    before = len(client.messages)
    client.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), mission_type))
    answered: set[int] = set()
    for _ in range(100):
        await sim.advance(sim.dt_s)
        for m in _since(client, before, "MISSION_REQUEST_INT"):
            if m.seq not in answered:
                answered.add(m.seq)
                client.send(items[m.seq])
        acks = _since(client, before, "MISSION_ACK")
        if acks:
            assert acks[-1].mission_type == mission_type
            return int(acks[-1].type)
    raise AssertionError("no MISSION_ACK")


async def _reply(sim, client, mark: int, kind: str) -> list[Any]:
    """Wait (bounded, in sim time) for ``kind`` after ``mark``: replies leave at once but reach
    this loop's socket a pass or two later."""
    await sim.wait_until(lambda: bool(_since(client, mark, kind)), 1.0)
    return _since(client, mark, kind)


async def _download(sim, client, mission_type: int = MISSION, as_int: bool = True) -> list[Any]:
    before = len(client.messages)
    client.send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
    (count,) = await _reply(sim, client, before, "MISSION_COUNT")
    assert count.mission_type == mission_type
    items = []
    request = (
        mavlink.MAVLink_mission_request_int_message if as_int else mavlink.MAVLink_mission_request_message
    )
    for seq in range(count.count):
        mark = len(client.messages)
        client.send(request(1, 1, seq, mission_type))
        (got,) = await _reply(sim, client, mark, "MISSION_ITEM_INT" if as_int else "MISSION_ITEM")
        assert got.seq == seq
        items.append(got)
    client.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
    return items


async def test_empty_lists_px4_has_none_ardupilot_has_home_at_zero(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    assert await _download(sim, client) == []
    sim2, client2 = await make_sim(flavour="ardupilot")
    (home,) = await _download(sim2, client2)
    assert (home.command, home.frame) == (WAYPOINT, mavlink.MAV_FRAME_GLOBAL)
    assert home.x == round(sim2.config.home.lat_deg * 1e7) and home.y == round(sim2.config.home.lon_deg * 1e7)
    assert await _download(sim2, client2, FENCE) == [] and await _download(sim2, client2, RALLY) == []


async def test_upload_download_round_trip_per_mission_type(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    mission = [
        _item(sim, 0, TAKEOFF, alt=5.0),
        _item(sim, 1, WAYPOINT, 20.0, 0.0, 5.0),
        _item(sim, 2, LAND, 20.0),
    ]
    assert await _upload(sim, client, mission) == mavlink.MAV_MISSION_ACCEPTED
    rally = [_item(sim, 0, 5100, -10.0, 5.0, 10.0, RALLY)]
    assert await _upload(sim, client, rally, RALLY) == mavlink.MAV_MISSION_ACCEPTED
    back = await _download(sim, client)
    assert [(m.command, m.x, m.y, m.z) for m in back] == [(m.command, m.x, m.y, m.z) for m in mission]
    assert back[0].current == 1  # the first item is the current one
    floats = await _download(sim, client, as_int=False)  # the deprecated MISSION_REQUEST: degrees as floats
    assert floats[1].x == pytest.approx(mission[1].x / 1e7, abs=1e-6)
    assert [(m.command, m.mission_type) for m in await _download(sim, client, RALLY)] == [(5100, RALLY)]
    assert await _download(sim, client, FENCE) == []

    before = len(client.messages)
    client.send(mavlink.MAVLink_mission_clear_all_message(1, 1, ALL))
    await sim.advance(0.1)
    assert [a.type for a in _since(client, before, "MISSION_ACK")] == [mavlink.MAV_MISSION_ACCEPTED]
    assert await _download(sim, client) == [] and await _download(sim, client, RALLY) == []


async def test_refused_upload_keeps_the_old_mission(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    good = [_item(sim, 0, TAKEOFF, alt=5.0)]
    assert await _upload(sim, client, good) == mavlink.MAV_MISSION_ACCEPTED
    servo = _item(sim, 1, 183)  # DO_SET_SERVO: not something this vehicle flies
    assert await _upload(sim, client, [good[0], servo]) == mavlink.MAV_MISSION_UNSUPPORTED
    local = mavlink.MAVLink_mission_item_int_message(1, 1, 0, mavlink.MAV_FRAME_LOCAL_NED, WAYPOINT, 0, 1,
                                                     0, 0, 0, 0, 0, 0, -5.0)  # fmt: skip
    assert await _upload(sim, client, [local]) == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    assert [m.command for m in await _download(sim, client)] == [TAKEOFF]


@pytest.mark.parametrize(("flavour", "retry_s", "timeout_s"), [("px4", 0.25, 5.0), ("ardupilot", 1.0, 8.0)])
async def test_an_unanswered_upload_is_requested_again_then_cancelled(
    make_sim: Factory, flavour: str, retry_s: float, timeout_s: float
) -> None:
    sim, client = await make_sim(flavour=flavour)
    before = len(client.messages)
    client.send(mavlink.MAVLink_mission_count_message(1, 1, 3, MISSION))
    await sim.advance(timeout_s - 0.5)
    requests = [m.seq for m in _since(client, before, "MISSION_REQUEST_INT")]
    assert set(requests) == {0} and len(requests) >= int((timeout_s - 0.5) / retry_s) - 1
    assert _since(client, before, "MISSION_ACK") == []
    await sim.advance(1.0)
    assert [a.type for a in _since(client, before, "MISSION_ACK")] == [
        mavlink.MAV_MISSION_OPERATION_CANCELLED
    ]
    assert len(await _download(sim, client)) == (0 if flavour == "px4" else 1)


async def test_px4_mission_start_arms_flies_the_items_and_lands_at_the_last(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    mission = [
        _item(sim, 0, TAKEOFF, alt=5.0),
        _item(sim, 1, WAYPOINT, 20.0, 10.0, 8.0),
        _item(sim, 2, LAND, 20.0, 10.0),
    ]
    assert await _upload(sim, client, mission) == mavlink.MAV_MISSION_ACCEPTED
    before = len(client.messages)
    assert await client.command_ack(sim, 1, 300, 0, 2) == ACCEPTED  # MISSION_START: AUTO.MISSION, armed
    assert sim.truth(1).mode == "AUTO.MISSION" and sim.truth(1).armed
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 60.0)
    truth = sim.truth(1)
    assert np.allclose(truth.position_ned_m, [20.0, 10.0, 0.0], atol=0.3) and not truth.crashed
    assert [m.seq for m in _since(client, before, "MISSION_ITEM_REACHED")] == [0, 1, 2]
    assert {m.seq for m in _since(client, before, "MISSION_CURRENT")} >= {0, 1, 2}


async def test_px4_refuses_mission_mode_without_a_mission(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="px4")
    assert (
        await client.command_ack(sim, 1, 176, 1, 4, 4) == 1
    )  # DO_SET_MODE AUTO.MISSION: TEMPORARILY_REJECTED
    assert await client.command_ack(sim, 1, 300, 0, 0) == DENIED  # MISSION_START


async def test_ardupilot_auto_needs_a_takeoff_first_and_rtl_ends_the_mission_at_home(
    make_sim: Factory,
) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    home_slot = _item(sim, 0, WAYPOINT)  # the placeholder ground stations send for item 0
    no_takeoff = [home_slot, _item(sim, 1, WAYPOINT, 15.0, 0.0, 6.0)]
    assert await _upload(sim, client, no_takeoff) == mavlink.MAV_MISSION_ACCEPTED
    assert await client.command_ack(sim, 1, 176, 1, 4) == ACCEPTED  # GUIDED
    assert await client.command_ack(sim, 1, 400, 1) == ACCEPTED  # arm on the ground
    assert await client.command_ack(sim, 1, 176, 1, 3) == FAILED  # AUTO: "Missing Takeoff Cmd"
    mission = [
        home_slot,
        _item(sim, 1, TAKEOFF, alt=6.0),
        _item(sim, 2, WAYPOINT, 15.0, -5.0, 6.0),
        _item(sim, 3, RTL),
    ]
    assert await _upload(sim, client, mission) == mavlink.MAV_MISSION_ACCEPTED
    before = len(client.messages)
    assert await client.command_ack(sim, 1, 300, 0, 0) == ACCEPTED  # MISSION_START: AUTO
    assert sim.truth(1).mode == "AUTO"
    assert await sim.wait_until(lambda: np.hypot(*sim.truth(1).position_ned_m[:2]) > 14.0, 40.0)
    assert await sim.wait_until(lambda: not sim.truth(1).armed, 60.0)
    assert np.allclose(sim.truth(1).position_ned_m, [0.0, 0.0, 0.0], atol=0.5)
    assert [m.seq for m in _since(client, before, "MISSION_ITEM_REACHED")] == [1, 2]
