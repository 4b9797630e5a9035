"""System: `swarmctl fly --sitl` publishes to a real mosquitto and obeys an MQTT `land`.

The whole product as an operator uses it: the CLI in its own process, the bundled
SITL over loopback UDP, a real broker, and this test as the operator's dashboard. The
broker is locked down as docs/telemetry.md says: logins from a password file, an ACL
that lets each user command only under its own name, and the controller on a TLS
listener with a client certificate. A `land` from a user the mission does not allow
is refused and the swarm flies on; the allowed operator's `land` ends the flight.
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

from tests.conftest import MosquittoBroker, Pki
from tests.system.harness import free_port_block

pytestmark = [pytest.mark.system, pytest.mark.timeout(150)]

PREFIX = "ops/fly"
VEHICLES = 3
USERS = {"gcs": "gcs-secret", "alice": "alice-secret", "mallory": "mallory-secret"}
ACL = f"""\
user gcs
topic readwrite {PREFIX}/#
user alice
topic read {PREFIX}/#
user mallory
topic read {PREFIX}/#
pattern write {PREFIX}/cmd/%u/+
"""


def write_mission(tmp_path: Path, broker: MosquittoBroker, pki: Pki) -> Path:
    password = tmp_path / "gcs.password"
    password.write_text(USERS["gcs"] + "\n")
    password.chmod(0o600)
    mission = {
        "name": "mqtt-ops",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 6.0,
        "vehicles": [{"count": VEHICLES, "id": "v{n}", "url": "udpin://127.0.0.1:{port}",
                      "port": free_port_block(VEHICLES), "system_id": 1}],
        "waypoints": [{"north_m": 150.0, "east_m": 0.0}],  # far: the operator lands first
        "mqtt": {"host": broker.host, "port": broker.tls_port, "topic_prefix": PREFIX,
                 "rate_hz": 2.0, "username": "gcs", "password_file": password.name,
                 "tls": {"ca_file": str(pki.ca), "cert_file": str(pki.client_cert),
                         "key_file": str(pki.client_key)},
                 "commands": {"allow": {"land": ["alice"], "hold": ["alice"], "rtl": ["alice"]}}},
        "log": {"directory": str(tmp_path / "logs")},
        "sitl": {"speedup": 4.0, "layout": {"type": "line", "spacing_m": 4.0}},
    }
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(mission))
    return path


async def test_fly_publishes_telemetry_and_lands_on_an_mqtt_command(
        tmp_path: Path, pki: Pki) -> None:
    broker = MosquittoBroker(tmp_path / "broker", passwords=USERS, acl=ACL, tls=pki.broker_tls())
    broker.directory.mkdir()
    broker.start()
    try:
        await fly_and_command(tmp_path, broker, pki)
    finally:
        broker.stop()


async def fly_and_command(tmp_path: Path, broker: MosquittoBroker, pki: Pki) -> None:
    mission = write_mission(tmp_path, broker, pki)
    summary = tmp_path / "summary.json"
    seen: dict[str, list[Any]] = {}
    refused_at = 0  # swarm/state messages seen when mallory's land was refused
    async with (aiomqtt.Client(broker.host, broker.port, identifier="alice", username="alice",
                               password=USERS["alice"]) as ops,
                aiomqtt.Client(broker.host, broker.port, identifier="mallory", username="mallory",
                               password=USERS["mallory"]) as mallory):
        await ops.subscribe(f"{PREFIX}/#", qos=1)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "swarmctl", "fly", str(mission), "--sitl", "--no-view",
            "--summary", str(summary), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        tried = sent = False
        try:
            async with asyncio.timeout(90):
                async for message in ops.messages:
                    topic = str(message.topic)
                    payload = message.payload
                    assert isinstance(payload, bytes)
                    if topic.startswith(f"{PREFIX}/cmd/"):
                        continue  # the operators' own commands (their ACL lets them read these)
                    seen.setdefault(topic, []).append(json.loads(payload))
                    state = seen.get(f"{PREFIX}/swarm/state", [])
                    if not tried and state and state[-1]["phase"] == "flock":
                        await mallory.publish(f"{PREFIX}/cmd/mallory/land", "", qos=1)
                        tried = True
                    if tried and not refused_at and seen.get(f"{PREFIX}/command/error"):
                        refused_at = len(state)
                    # two telemetry periods after the refusal the swarm still flocks: now land
                    if refused_at and not sent and len(state) >= refused_at + 2:
                        await ops.publish(f"{PREFIX}/cmd/alice/land", '{"id": "op-1"}', qos=1)
                        sent = True
                    status = seen.get(f"{PREFIX}/status", [])
                    if status and status[-1]["online"] is False:
                        break
                out, err = await proc.communicate()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert tried and refused_at, f"never saw the flock phase or the refusal; stderr: {err.decode()[-2000:]}"
    states = seen[f"{PREFIX}/swarm/state"]
    assert all(s["phase"] == "flock" for s in states[refused_at - 1:refused_at + 2])
    assert seen[f"{PREFIX}/command/error"] == [{
        "topic": f"{PREFIX}/cmd/mallory/land", "error": "sender 'mallory' may not land "
        "(mqtt.commands.allow.land)", "code": "unauthorised", "id": None, "sender": "mallory",
        "action": "land"}]
    assert "MQTT: 1 operator command(s) refused (unauthorised 1)" in err.decode()
    assert sent, f"never saw the flock phase; stderr: {err.decode()[-2000:]}"
    assert proc.returncode == 1, err.decode()[-2000:]  # stopped before the last waypoint
    assert seen[f"{PREFIX}/command/ack"] == [{"action": "land", "vehicle": None, "id": "op-1",
                                              "sender": "alice"}]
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
