"""The console server over real loopback HTTP and WebSocket: the token, the command path,
the push (rate, drop-oldest, other origins), the replay mode. No browser, no flight."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from dataclasses import replace
from typing import Any

import aiohttp
import numpy as np
import pytest

from swarmctl.console.protocol import min_separation_m, read_motion_frame, snapshot_message
from swarmctl.console.server import ConsoleServer, content_security_policy, parse_bind
from swarmctl.errors import UserError
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.commands import OperatorCommand

IDS = ("px4-1", "px4-2", "px4-3")
HELLO: dict[str, Any] = {"type": "hello", "mode": "live", "mission": "t", "vehicle_ids": list(IDS)}
TOKEN = "s3cret-token"


def _snapshot(t: float, north_m: float = 0.0) -> SwarmSnapshot:
    vehicles = tuple(
        VehicleSnapshot(vid, k + 1, "flocking", "OFFBOARD", True, (north_m + 5.0 * k, 0.0, -10.0),
                        (1.0, 0.0, 0.0))
        for k, vid in enumerate(IDS)
    )
    return SwarmSnapshot(time_s=t, elapsed_s=t, vehicles=vehicles, compactness_m=6.7, phase="flock")


@pytest.fixture
async def server() -> AsyncIterator[ConsoleServer]:
    srv = ConsoleServer(HELLO, token=TOKEN, host="127.0.0.1", port=0, rate_hz=10.0)
    await srv.start()
    try:
        yield srv
    finally:
        await srv.close()


async def _post(url: str, body: Any, token: str | None) -> tuple[int, dict[str, Any]]:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    data = body if isinstance(body, bytes) else json.dumps(body).encode()
    async with aiohttp.ClientSession() as s, s.post(url + "api/command", data=data, headers=headers) as r:
        return r.status, await r.json()


def test_parse_bind() -> None:
    assert parse_bind("8765") == ("127.0.0.1", 8765)
    assert parse_bind("0.0.0.0:80") == ("0.0.0.0", 80)
    assert parse_bind("[::1]:9000") == ("::1", 9000)
    assert parse_bind("0") == ("127.0.0.1", 0)
    for bad in ("", "x", "host:", "1:99999", "-1"):
        with pytest.raises(UserError, match="--web"):
            parse_bind(bad)


async def test_a_command_needs_the_token_and_joins_the_queue_with_its_ack(server: ConsoleServer) -> None:
    status, body = await _post(server.url, {"action": "land"}, None)
    assert (status, body["code"]) == (401, "unauthorised")
    status, body = await _post(server.url, {"action": "land"}, "wrong-token")
    assert (status, body["code"]) == (401, "unauthorised")
    assert server.commands.empty()

    status, body = await _post(server.url, {"action": "hold", "vehicle": "px4-2", "id": "r7"}, TOKEN)
    assert status == 200 and body["ok"]
    assert body["ack"] == {"action": "hold", "vehicle": "px4-2", "id": "r7", "sender": "web"}
    assert server.commands.get_nowait() == OperatorCommand("hold", "px4-2", "r7", "web")
    status, body = await _post(server.url, {"action": "resume", "vehicle": "all"}, TOKEN)
    assert status == 200 and server.commands.get_nowait() == OperatorCommand("resume", None, None, "web")
    assert server.stats.commands == 2 and server.stats.refused == 2


@pytest.mark.parametrize(("body", "code"), [
    ({"action": "fly-away"}, "unknown_action"),
    ({"action": "land", "vehicle": "px4-9"}, "malformed"),
    ({"action": "land", "extra": 1}, "malformed"),
    ({"vehicle": "px4-1"}, "malformed"),
    (b"\xff\xfe", "malformed"),
    (b"[" * 50 + b"]" * 50, "too_deep"),
    (json.dumps({"action": "land", "id": "x" * 5000}).encode(), "too_large"),
])
async def test_a_bad_command_body_is_refused_with_the_mqtt_code(server: ConsoleServer, body: Any,
                                                                 code: str) -> None:
    status, reply = await _post(server.url, body, TOKEN)
    assert status == 400 and reply["code"] == code and not reply["ok"], reply
    assert server.commands.empty()
    assert any(e["level"] == "command" and code in e["text"] for e in server.events)


async def test_the_page_gets_hello_then_rate_limited_snapshots_and_events() -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=5.0)
    await srv.start()
    try:
        async with aiohttp.ClientSession() as s, s.ws_connect(srv.url + "ws") as ws:
            first = json.loads((await ws.receive(timeout=5)).data)
            assert first == HELLO
            for _ in range(200):  # the page is registered once the handler sent the hello
                if srv.stats.pages:
                    break
                await asyncio.sleep(0.01)
            kept = [srv.offer(_snapshot(t / 20.0, north_m=t)) for t in range(20)]  # 20 Hz for 1 s
            assert sum(kept) == 5  # 5 Hz of snapshot time
            srv.event(1.0, "px4-1: flocking -> holding", "info")
            got: list[dict[str, Any]] = []
            while not any(m["type"] == "event" for m in got) or not any(
                    m["type"] == "snapshot" for m in got):
                got.append(json.loads((await ws.receive(timeout=5)).data))
            snap = next(m for m in got if m["type"] == "snapshot")
            assert [v["vehicle_id"] for v in snap["vehicles"]] == list(IDS)
            assert snap["min_separation_m"] == 5.0 and snap["vehicles"][0]["heading_deg"] == 0.0
            assert snap["vehicles"][0]["altitude_m"] == 10.0
            # the push task took the newest kept snapshot; older ones were replaced, not queued
            assert snap["time_s"] >= 0.8 - 1e-9 or srv.stats.replaced > 0
            event = next(m for m in got if m["type"] == "event")
            assert event["text"] == "px4-1: flocking -> holding"
    finally:
        await srv.close()


async def test_snapshots_after_jittery_ticks_keep_the_rate_and_never_exceed_it() -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=10.0)
    srv._pages.add(object())  # type: ignore[arg-type]  # someone is looking (no push task runs)
    rng = np.random.default_rng(3)
    # every other 20 Hz tick, its end a few milliseconds either side of the 100 ms schedule
    times = [0.1 * k + float(rng.uniform(-0.004, 0.004)) for k in range(100)]
    assert sum(srv.offer(_snapshot(t)) for t in times) == 100  # the full 10 Hz, none lost
    # offered faster than the rate (every 20 Hz tick, jittered): at most one per period
    srv2 = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=10.0)
    srv2._pages.add(object())  # type: ignore[arg-type]
    fast = [0.05 * k + float(rng.uniform(-0.004, 0.004)) for k in range(200)]
    kept = [t for t in fast if srv2.offer(_snapshot(t))]
    assert 99 <= len(kept) <= 101
    assert all(len([t for t in kept if a <= t < a + 1.0]) <= 11 for a in np.arange(0.0, 9.0, 0.25))


async def _open_page(srv: ConsoleServer, s: aiohttp.ClientSession) -> aiohttp.ClientWebSocketResponse:
    ws = await s.ws_connect(srv.url + "ws")
    assert json.loads((await ws.receive(timeout=5)).data)["type"] == "hello"
    for _ in range(200):  # registered once the handler sent the hello
        if srv.stats.pages:
            break
        await asyncio.sleep(0.01)
    return ws


async def test_motion_frames_between_snapshots_reach_the_page_in_order_as_binary() -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=10.0)
    await srv.start()
    try:
        async with aiohttp.ClientSession() as s:
            ws = await _open_page(srv, s)
            pos = np.array([[1.0, 2.0, -10.0], [6.0, 2.0, -10.0], [11.0, np.nan, -10.0]])
            vel = np.array([[1.0, 0.0, 0.0]] * 3)
            assert srv.offer(_snapshot(0.0))
            got: list[Any] = [json.loads((await ws.receive(timeout=5)).data)]
            for t, p in ((0.1, pos), (0.2, pos + 1.0)):
                assert srv.offer_motion(t, p, vel)
                got.append((await ws.receive(timeout=5)).data)
            assert got[0]["type"] == "snapshot"
            assert all(isinstance(m, bytes) for m in got[1:])  # binary frames, not JSON text
            (t1, p1, v1), (t2, p2, _) = (read_motion_frame(m) for m in got[1:])
            assert (t1, t2) == (0.1, 0.2)
            np.testing.assert_allclose(p1, pos, rtol=1e-6)  # float32 on the wire; NaN kept
            np.testing.assert_allclose(p2, pos + 1.0, rtol=1e-6)
            np.testing.assert_allclose(v1, vel)
            assert srv.stats.motion_pushed == 2 and srv.stats.pushed == 1
            # a snapshot is the page's last_snapshot: a page opening later starts from it
            assert json.loads(srv.last_snapshot_json or "null")["time_s"] == 0.0
            await ws.close()
    finally:
        await srv.close()


async def test_motion_frames_keep_the_rate_and_never_displace_a_snapshot() -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=10.0)
    srv._pages.add(object())  # type: ignore[arg-type]  # someone is looking (no push task runs)
    zeros = np.zeros((3, 3))
    # snapshots at 4 Hz, motion frames every 20 Hz tick: 10 frames a second in all
    kept = []
    for k in range(200):
        t = 0.05 * k
        if k % 5 == 0:
            kept.append(("snapshot", t, srv.offer(_snapshot(t))))
        else:
            kept.append(("motion", t, srv.offer_motion(t, zeros, zeros)))
        srv._pending = None  # the push task took it
    frames = [t for _kind, t, ok in kept if ok]
    assert 99 <= len(frames) <= 101  # 10 Hz over 10 s, whatever the mix
    # a snapshot the schedule refused is owed: the next frame kept is that snapshot, not motion
    srv3 = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=10.0)
    srv3._pages.add(object())  # type: ignore[arg-type]
    assert srv3.offer_motion(0.0, zeros, zeros)
    srv3._pending = None
    assert not srv3.offer(_snapshot(0.03))  # too early
    assert srv3.offer_motion(0.1, zeros, zeros)
    assert isinstance(srv3._pending, tuple) and srv3._pending[0].time_s == 0.03
    # and a kept snapshot not yet taken by the push task is not replaced by a motion frame
    assert not srv3.offer_motion(0.2, zeros, zeros)
    assert isinstance(srv3._pending, tuple)


async def test_a_page_that_does_not_read_costs_only_dropped_snapshots() -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, port=0, rate_hz=1000.0)
    await srv.start()
    try:
        async with aiohttp.ClientSession() as s, s.ws_connect(srv.url + "ws") as ws:
            await ws.receive(timeout=5)
            for _ in range(200):
                if srv.stats.pages:
                    break
                await asyncio.sleep(0.01)
            for k in range(300):  # the page never reads; each offer must still return at once
                srv.offer(_snapshot(k * 0.01))
                await asyncio.sleep(0)
            st = srv.stats
            assert st.accepted == 300
            # each kept snapshot was pushed or replaced by a newer one; at most one waits and
            # one is being encoded: nothing queues up behind a page that does not read
            assert 0 <= st.accepted - st.pushed - st.replaced <= 2, st
            # one page holds at most one snapshot waiting: memory does not grow with the backlog
            page = next(iter(srv._pages))
            assert page.snapshot is None or isinstance(page.snapshot, str)
    finally:
        await srv.close()


async def test_a_page_of_another_origin_is_refused(server: ConsoleServer) -> None:
    async with aiohttp.ClientSession() as s:
        with pytest.raises(aiohttp.WSServerHandshakeError) as err:
            await s.ws_connect(server.url + "ws", headers={"Origin": "http://evil.example"})
        assert err.value.status == 403
        host = server.url.split("//", 1)[1].rstrip("/")
        async with s.ws_connect(server.url + "ws", headers={"Origin": f"http://{host}"}) as ws:
            assert json.loads((await ws.receive(timeout=5)).data)["type"] == "hello"


async def test_state_without_a_page_is_built_on_demand(server: ConsoleServer) -> None:
    assert server.offer(_snapshot(3.0)) is False  # nobody is looking: nothing pushed
    async with aiohttp.ClientSession() as s, s.get(server.url + "api/state") as r:
        body = await r.json()
    assert body["snapshot"]["time_s"] == 3.0 and body["hello"] == HELLO
    assert server.stats.pushed == 0


async def test_a_replay_console_is_read_only_and_serves_its_frames() -> None:
    replay = {"time_s": [0.0, 1.0], "position_ne_m": [[[0, 0]], [[1, 0]]]}
    srv = ConsoleServer({**HELLO, "mode": "replay"}, replay=replay, port=0)
    await srv.start()
    try:
        status, body = await _post(srv.url, {"action": "land"}, TOKEN)
        assert (status, body["code"]) == (403, "disabled")
        async with aiohttp.ClientSession() as s, s.get(srv.url + "api/replay") as r:
            assert await r.json() == replay
    finally:
        await srv.close()


async def test_a_port_in_use_is_one_line() -> None:
    srv = ConsoleServer(HELLO, port=0)
    await srv.start()
    try:
        other = ConsoleServer(HELLO, port=srv.port)
        with pytest.raises(UserError, match=f"--web 127.0.0.1:{srv.port}: cannot listen"):
            await other.start()
    finally:
        await srv.close()


def test_min_separation_counts_airborne_vehicles_only() -> None:
    snap = _snapshot(0.0)
    assert min_separation_m(snap.vehicles) == 5.0
    landed = (snap.vehicles[0], *(replace(v, phase="landed") for v in snap.vehicles[1:]))
    assert min_separation_m(landed) is None
    msg = snapshot_message(snap, target_ne_m=[float("nan"), 1.0])
    assert msg["target_ne_m"] is None and msg["vehicles"][0]["position_ned_m"] == [0.0, 0.0, -10.0]


async def test_the_page_is_served_with_a_policy_that_admits_only_its_server_and_tile_host(
        server: ConsoleServer) -> None:
    async with aiohttp.ClientSession() as s, s.get(server.url) as r:
        assert r.status == 200 and "<canvas" in await r.text()
        policy = r.headers["Content-Security-Policy"]
        assert r.headers["X-Content-Type-Options"] == "nosniff"
    assert "default-src 'self'" in policy and "connect-src 'self'" in policy
    assert "img-src 'self' data:;" in policy
    assert "https://tile.example.org" in content_security_policy("https://tile.example.org/{z}/{x}/{y}.png")
    assert content_security_policy("javascript:alert(1)") == content_security_policy(None)


@pytest.mark.parametrize(("host", "deflated"), [("127.0.0.1", False), ("0.0.0.0", True)])
async def test_snapshots_are_deflated_only_for_pages_off_this_machine(host: str, deflated: bool) -> None:
    srv = ConsoleServer(HELLO, token=TOKEN, host=host, port=0)
    await srv.start()
    try:
        url = f"http://127.0.0.1:{srv.port}/ws"  # a listener on every interface answers loopback too
        async with aiohttp.ClientSession() as s, s.ws_connect(url, compress=15) as ws:
            assert json.loads((await ws.receive(timeout=5)).data) == HELLO
            assert bool(ws.compress) is deflated
    finally:
        await srv.close()
