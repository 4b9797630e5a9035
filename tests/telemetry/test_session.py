"""FlightTelemetry wires tlog, trace, MQTT, view and summary from a mission (real broker)."""

from __future__ import annotations

import asyncio
import io
import json
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import aiomqtt

from swarmctl.mission import parse_mission
from swarmctl.telemetry.session import FlightTelemetry
from swarmctl.trace import Trace
from tests.conftest import MosquittoBroker
from tests.telemetry.test_recorder import T0, _ticks, encoder, heartbeat, read_tlog
from tests.telemetry.test_view_summary import swarm, vehicle


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def mission_dict(log_dir: Path, broker: MosquittoBroker | None) -> dict[str, Any]:
    d: dict[str, Any] = {
        "name": "wired",
        "origin": {"lat_deg": 47.4, "lon_deg": 8.5, "alt_m": 400.0},
        "vehicles": [{"count": 4, "id": "px4-{n}", "url": "udpin://127.0.0.1:{port}",
                      "port": 14540, "system_id": 1}],
        "waypoints": [{"north_m": 40, "east_m": 5}],
        "obstacles": [{"type": "circle", "center": [20, 0], "radius": 1}],
        "log": {"directory": str(log_dir)},
    }
    if broker is not None:
        d["mqtt"] = {"host": broker.host, "port": broker.port, "topic_prefix": "t/wired",
                     "rate_hz": 20, "commands": {"allow": {"land": ["ops"]}}}
    return d


async def test_a_flight_writes_every_file_and_publishes(tmp_path: Path,
                                                       mosquitto: MosquittoBroker) -> None:
    mission = parse_mission(mission_dict(tmp_path / "logs", mosquitto))
    out = io.StringIO()
    network, loop = SimpleNamespace(taps=[]), SimpleNamespace(tick_hooks=[])
    received: list[str] = []
    async with aiomqtt.Client(mosquitto.host, mosquitto.port) as watcher:
        await watcher.subscribe("t/wired/swarm/state")
        async with FlightTelemetry(mission, stream=out,
                                   started=datetime(2026, 1, 1, tzinfo=UTC)) as telemetry:
            telemetry.attach(network=network, loop=loop)
            assert network.taps == [telemetry.tlog] and loop.tick_hooks == [telemetry.trace]
            await asyncio.wait_for(telemetry.bridge.connected.wait(), 10)
            for k, tick in enumerate(_ticks(5)):
                network.taps[0]("in", heartbeat(encoder(1)), T0 + k)
                loop.tick_hooks[0](tick)
                vs = tuple(vehicle(i, arrived=k == 4) for i in range(1, 5))
                telemetry.update(swarm(tick.time_s, vs, compactness=3.0))
            await watcher.publish("t/wired/cmd/ops/land", "", qos=1)
            async with asyncio.timeout(10):
                async for message in watcher.messages:
                    received.append(str(message.topic))
                    if len(received) == 5:
                        break
                while not (cmds := telemetry.commands()):  # noqa: ASYNC110 - queue poll
                    await asyncio.sleep(0.01)
            summary = telemetry.finish(duration_s=9.5)
    assert received == ["t/wired/swarm/state"] * 5
    assert [c.action for c in cmds] == ["land"]
    stem = tmp_path / "logs" / "wired-20260101-000000"
    assert [m.get_type() for m in read_tlog(stem.with_suffix(".tlog"))] == ["HEARTBEAT"] * 5
    trace = Trace.load(Path(f"{stem}.trace.npz"))
    assert trace.ticks == 5 and trace.vehicle_ids == ("px4-1", "px4-2", "px4-3", "px4-4")
    assert trace.obstacle_points.shape[0] > 0
    data = read_json(Path(f"{stem}.summary.json"))
    assert data["arrived_count"] == 4 and data["duration_s"] == 9.5 and data["success"]
    assert summary.success
    text = out.getvalue()
    assert "wired t=" in text and "arrived 4/4" in text and "summary.json" in text


async def test_without_mqtt_or_logs_nothing_is_written(tmp_path: Path) -> None:
    d = mission_dict(tmp_path / "logs", None)
    d["log"] = {"directory": str(tmp_path / "logs"), "tlog": False, "trace": False,
                "summary": False}
    mission = parse_mission(d)
    out = io.StringIO()
    async with FlightTelemetry(mission, stream=out) as telemetry:
        assert telemetry.bridge is None and telemetry.tlog is None and telemetry.trace is None
        telemetry.update(swarm(0.0, (vehicle(1),)))
        assert telemetry.commands() == []
        summary = telemetry.finish()
    assert not (tmp_path / "logs").exists()
    assert summary.vehicles[0].vehicle_id == "px4-1"


async def test_summary_path_option_writes_a_copy(tmp_path: Path) -> None:
    mission = parse_mission(mission_dict(tmp_path / "logs", None))
    target = tmp_path / "elsewhere" / "s.json"
    async with FlightTelemetry(mission, stream=io.StringIO(), summary_path=target,
                               view=False, started=datetime(2026, 1, 1, tzinfo=UTC)) as telemetry:
        telemetry.update(swarm(0.0, (vehicle(1),)))
        telemetry.finish(print_summary=False)
    assert read_json(target)["mission"] == "wired"
    own = tmp_path / "logs" / "wired-20260101-000000.summary.json"
    assert own.read_text() == target.read_text()
    assert telemetry.written_files()[-2:] == [own, target]
