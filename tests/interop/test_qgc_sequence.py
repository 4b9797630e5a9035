"""QGroundControl's connection sequence, emulated with pymavlink against a paced (real-time)
vehicle: AUTOPILOT_VERSION, the full parameter download (re-requesting any index that did
not arrive), then the mission, fence and rally downloads its capabilities allow; all of it
must finish in under 5 s of wall time, as QGroundControl's initial connect does on a real
vehicle (QGC InitialConnectStateMachine: autopilot version, parameters, plans)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from tests.sitl.client import MavClient

pytestmark = pytest.mark.timeout(60)
BUDGET_S = 5.0


async def _until(client: MavClient, since: int, pred: Callable[[Any], bool], timeout_s: float) -> list[Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = [m for m in client.messages[since:] if pred(m)]
        if got:
            return got
        await asyncio.sleep(0.005)
    raise AssertionError("no answer")


def _is(kind: str, **fields: int) -> Callable[[Any], bool]:
    def match(m: Any) -> bool:
        return bool(m.get_type() == kind and all(getattr(m, k) == v for k, v in fields.items()))

    return match


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_qgroundcontrol_connect_sequence_completes_in_under_five_seconds(flavour: str) -> None:
    cfg = SimConfig(vehicles=(VehicleConfig(1, flavour),), ports=PortsConfig(base_port=0))  # type: ignore[arg-type]
    async with Simulator(cfg) as sim:  # paced: real time
        client = await MavClient().open()
        client.auto_heartbeat = True
        try:
            client.remote = ("127.0.0.1", sim.vehicle_ports[0])
            start = time.monotonic()
            client.heartbeat(sim.vehicle_ports[0])
            await _until(client, 0, lambda m: m.get_type() == "HEARTBEAT", 3.0)

            mark = len(client.messages)
            client.command(1, mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
            (version,) = (await _until(client, mark, lambda m: m.get_type() == "AUTOPILOT_VERSION", 3.0))[:1]
            caps = version.capabilities
            assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT

            mark = len(client.messages)
            client.send(mavlink.MAVLink_param_request_list_message(1, 1))
            first = (await _until(client, mark, lambda m: m.get_type() == "PARAM_VALUE", 3.0))[0]
            count = first.param_count
            for _ in range(3):  # QGC re-requests the indices it is missing, by index
                await asyncio.sleep(0.3)
                have = {m.param_index for m in client.messages[mark:] if m.get_type() == "PARAM_VALUE"}
                missing = [k for k in range(count) if k not in have]
                if not missing:
                    break
                for k in missing:
                    client.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", k))
            have = {m.param_index for m in client.messages[mark:] if m.get_type() == "PARAM_VALUE"}
            assert have >= set(range(count))

            plans = [0]
            if caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE:
                plans.append(1)
            if caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY:
                plans.append(2)
            assert plans == [0, 1, 2]
            for mission_type in plans:
                mark = len(client.messages)
                client.send(mavlink.MAVLink_mission_request_list_message(1, 1, mission_type))
                (n,) = await _until(client, mark, _is("MISSION_COUNT", mission_type=mission_type), 3.0)
                for seq in range(n.count):
                    mark = len(client.messages)
                    client.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, mission_type))
                    await _until(client, mark, _is("MISSION_ITEM_INT", seq=seq), 3.0)
                client.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, mission_type))
            elapsed = time.monotonic() - start
            assert elapsed < BUDGET_S, f"QGC's connect sequence took {elapsed:.2f} s"
        finally:
            client.close()
