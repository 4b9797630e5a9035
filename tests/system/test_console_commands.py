"""System tier: operator commands from the web console (real HTTP on loopback) during a SITL
flight: a vehicle held from the console and resumed rejoins the flock and the mission ends
with every vehicle arrived; a command without the token changes nothing."""

from __future__ import annotations

import asyncio
import json
import socket
from typing import Any

import aiohttp
import pytest

from swarmctl.commands.fly import WebOptions, fly
from tests.system.harness import load_on_free_ports

# long: the page tests (tests/console/test_page.py) hold and resume a vehicle from its row in
# CI; this one flies the whole mission to its end after the resume.
pytestmark = [pytest.mark.system, pytest.mark.long, pytest.mark.timeout(150)]

TOKEN = "console-test-token"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _state(s: aiohttp.ClientSession, base: str) -> dict[str, Any]:
    async with s.get(base + "api/state") as r:
        body: dict[str, Any] = await r.json()
        return body


async def _phase_of(s: aiohttp.ClientSession, base: str, vid: str) -> str | None:
    snap = (await _state(s, base))["snapshot"]
    if snap is None:
        return None
    phase: str = next(v["phase"] for v in snap["vehicles"] if v["vehicle_id"] == vid)
    return phase


async def _until(s: aiohttp.ClientSession, base: str, vid: str, phase: str, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while await _phase_of(s, base, vid) != phase:  # noqa: ASYNC110 -- state lives in another process: poll it
            await asyncio.sleep(0.1)


async def test_hold_then_resume_from_the_console_rejoins_the_flock(tmp_path):
    mission = load_on_free_ports("demo.yaml",
                                 log={"directory": str(tmp_path / "logs"), "tlog": False, "trace": False})
    port = _free_port()
    base = f"http://127.0.0.1:{port}/"
    summary = tmp_path / "summary.json"
    flight = asyncio.create_task(fly(mission, sitl=True, summary_path=summary, view=False,
                                     web=WebOptions("127.0.0.1", port, token=TOKEN)))
    async with aiohttp.ClientSession() as s:
        async with asyncio.timeout(60):
            while True:
                try:
                    snap = (await _state(s, base))["snapshot"]
                except aiohttp.ClientConnectionError:
                    snap = None
                if snap is not None and snap["phase"] == "flock":
                    break
                await asyncio.sleep(0.2)
        body = json.dumps({"action": "hold", "vehicle": "px4-2"})
        async with s.post(base + "api/command", data=body) as r:  # no token: refused, nothing held
            assert r.status == 401
        await asyncio.sleep(1.0)
        assert await _phase_of(s, base, "px4-2") == "flocking"
        auth = {"Authorization": f"Bearer {TOKEN}"}
        async with s.post(base + "api/command", data=body, headers=auth) as r:
            assert r.status == 200, await r.text()
        await _until(s, base, "px4-2", "holding", 10)
        await asyncio.sleep(2.0)
        async with s.post(base + "api/command", data=json.dumps({"action": "resume"}), headers=auth) as r:
            assert r.status == 200
        await _until(s, base, "px4-2", "flocking", 15)
        events = [e["text"] for e in (await _state(s, base))["events"]]
    code = await asyncio.wait_for(flight, 100)
    data = json.loads(summary.read_text())
    assert code == 0, data["notes"]
    assert all(v["arrived"] for v in data["vehicles"]), data["vehicles"]
    assert "px4-2: flocking -> holding (operator command hold)" in events
    assert "px4-2: holding -> rejoining (operator command resume)" in events
    assert any(t.startswith("command refused (unauthorised)") for t in events)
