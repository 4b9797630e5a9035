"""System tier: an operator command over MQTT (real mosquitto) ends a SITL flight with a landing."""

from __future__ import annotations

import asyncio
import json

import aiomqtt
import pytest

from swarmctl.commands.fly import fly
from tests.system.harness import load_on_free_ports

pytestmark = [pytest.mark.system, pytest.mark.timeout(150)]


async def test_mqtt_land_command_lands_every_vehicle(mosquitto, tmp_path):
    mission = load_on_free_ports(
        "shared-port.yaml",
        waypoints=[{"name": "far", "north_m": 120.0, "east_m": 0.0}],
        geofence=None,
        # commands are off unless the mission allows a sender (docs/telemetry.md#operator-commands)
        mqtt={"host": mosquitto.host, "port": mosquitto.port, "topic_prefix": "op",
              "commands": {"allow": {"land": ["ops"]}}},
        log={"directory": str(tmp_path / "logs"), "tlog": False, "trace": False},
    )
    summary = tmp_path / "summary.json"
    flight = asyncio.create_task(fly(mission, sitl=True, summary_path=summary, view=False))
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as client:
        await client.subscribe("op/swarm/state")
        flocking = False
        async with asyncio.timeout(90):
            async for message in client.messages:
                state = json.loads(bytes(message.payload))
                if state.get("phase") == "flock":
                    flocking = True
                    break
        assert flocking
        await client.publish("op/cmd/ops/land", "", qos=1)
        code = await asyncio.wait_for(flight, 90)
    assert code == 1  # stopped before the waypoint, on purpose
    data = json.loads(summary.read_text())
    assert any("operator command land" in n for n in data["notes"])
    assert all(v["final_phase"] in ("landing", "landed") for v in data["vehicles"]), data["vehicles"]
    # Landing is confirmed by telemetry (on the ground or disarmed); a failure would be a note.
    assert not any("not on the ground" in n or "no COMMAND_ACK" in n for n in data["notes"])
    assert all(not v.get("note") for v in data["vehicles"]), data["vehicles"]
