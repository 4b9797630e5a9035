"""System: `swarmctl fly --sitl` publishes to a real mosquitto and obeys an MQTT `land`.

The whole product as an operator uses it: the CLI in its own process, the bundled
SITL over loopback UDP, a real broker, and this test as the operator's dashboard.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
import yaml

from tests.conftest import MosquittoBroker
from tests.system.harness import free_port_block

pytestmark = [pytest.mark.system, pytest.mark.timeout(150)]

PREFIX = "ops/fly"
VEHICLES = 3


def write_mission(tmp_path: Path, broker: MosquittoBroker) -> Path:
    mission = {
        "name": "mqtt-ops",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 6.0,
        "vehicles": [{"count": VEHICLES, "id": "v{n}", "url": "udpin://127.0.0.1:{port}",
                      "port": free_port_block(VEHICLES), "system_id": 1}],
        "waypoints": [{"north_m": 150.0, "east_m": 0.0}],  # far: the operator lands first
        "mqtt": {"host": broker.host, "port": broker.port, "topic_prefix": PREFIX,
                 "rate_hz": 2.0},
        "log": {"directory": str(tmp_path / "logs")},
        "sitl": {"speedup": 4.0, "layout": {"type": "line", "spacing_m": 4.0}},
    }
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(mission))
    return path


async def test_fly_publishes_telemetry_and_lands_on_an_mqtt_command(
        tmp_path: Path, mosquitto: MosquittoBroker) -> None:
    mission = write_mission(tmp_path, mosquitto)
    summary = tmp_path / "summary.json"
    seen: dict[str, list[Any]] = {}
    async with aiomqtt.Client(mosquitto.host, mosquitto.port, identifier="operator") as ops:
        await ops.subscribe(f"{PREFIX}/#", qos=1)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "swarmctl", "fly", str(mission), "--sitl", "--no-view",
            "--summary", str(summary), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        sent = False
        try:
            async with asyncio.timeout(90):
                async for message in ops.messages:
                    topic = str(message.topic)
                    payload = message.payload
                    assert isinstance(payload, bytes)
                    seen.setdefault(topic, []).append(json.loads(payload))
                    state = seen.get(f"{PREFIX}/swarm/state", [])
                    if not sent and state and state[-1]["phase"] == "flock":
                        await ops.publish(f"{PREFIX}/command",
                                          '{"action": "land", "id": "op-1"}', qos=1)
                        sent = True
                    status = seen.get(f"{PREFIX}/status", [])
                    if status and status[-1]["online"] is False:
                        break
                out, err = await proc.communicate()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert sent, f"never saw the flock phase; stderr: {err.decode()[-2000:]}"
    assert proc.returncode == 1, err.decode()[-2000:]  # stopped before the last waypoint
    assert seen[f"{PREFIX}/command/ack"] == [{"action": "land", "vehicle": None, "id": "op-1"}]
    assert seen[f"{PREFIX}/status"][0]["online"] is True
    assert seen[f"{PREFIX}/status"][-1] == {**seen[f"{PREFIX}/status"][0], "online": False,
                                            "reason": "stopped"}
    for n in range(1, VEHICLES + 1):
        states = seen[f"{PREFIX}/vehicles/v{n}/state"]
        assert any(s["phase"] == "flocking" and s["armed"] for s in states)
        # the SITL answers TIMESYNC: a round trip, and positions measured a moment ago
        flying = [s for s in states if s["phase"] == "flocking"]
        assert all(s["rtt_s"] is not None and 0.0 <= s["rtt_s"] < 0.5 for s in flying)
        assert all(0.0 <= s["telemetry_age_s"] < 1.0 for s in flying)
        assert -states[-1]["position_ned_m"][2] < 1.0, "landed at the end"
    result = json.loads(summary.read_text())
    assert result["arrived_count"] == 0 and not result["success"]
    for v in result["vehicles"]:
        assert 0.0 <= v["telemetry_age_median_s"] <= v["telemetry_age_max_s"]
        assert 0.0 <= v["rtt_median_s"] <= v["rtt_max_s"]
    assert any("land" in note for note in result["notes"]), result["notes"]
    assert "arrived 0/3" in out.decode()
    assert list((tmp_path / "logs").glob("mqtt-ops-*.tlog"))
