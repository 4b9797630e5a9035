"""A live console without a flight: the real ConsoleServer fed synthetic frames at 10 Hz as
``swarmctl fly --web`` feeds it (a snapshot in two frames of five, 4 Hz; motion frames between).

For the browser tests of the page at 250 vehicles, tiles and reconnection
(tests/console/test_page.py), and for bench/bench_console_page.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
from collections.abc import Iterator
from typing import Any

from swarmctl.console.protocol import hello_message
from swarmctl.console.server import ConsoleServer
from swarmctl.mission import Mission, parse_mission, read_yaml
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from tests.system.harness import MISSIONS


def synthetic_snapshot(t: float, ids: list[str]) -> SwarmSnapshot:
    side = math.ceil(math.sqrt(len(ids)))
    vehicles = []
    for k, vid in enumerate(ids):
        a = 0.2 * t + 0.01 * k
        n0, e0 = 4.0 * (k // side), 4.0 * (k % side)
        n, e = n0 + 3.0 * math.cos(a), e0 + 3.0 * math.sin(a)
        vn, ve = -0.6 * math.sin(a), 0.6 * math.cos(a)
        phase = ("flocking", "holding", "landing", "stale")[k % 4] if k % 10 == 0 else "flocking"
        vehicles.append(VehicleSnapshot(vid, k + 1, phase, "OFFBOARD", True, (n, e, -10.0), (vn, ve, 0.0),
                                        telemetry_age_s=0.05, rtt_s=0.004, guard_interventions=k % 7))
    return SwarmSnapshot(time_s=t, elapsed_s=t, vehicles=tuple(vehicles), compactness_m=30.0,
                         waypoint_index=0, waypoint_count=2, phase="flock")


class ThreadedConsole:
    """A live ConsoleServer fed synthetic frames at 10 Hz, on its own event loop in a thread
    (the browser, Playwright's sync API, keeps the test's thread). ``stop()`` and ``start()``
    again serve on the same port with the same token: a server that went away and came back."""

    def __init__(self, hello: dict[str, Any], ids: list[str], token: str = "test-token") -> None:
        self.hello, self.ids, self.token = hello, ids, token
        self.port = 0
        self.t = 0.0
        self.server: ConsoleServer | None = None
        self._feeder: asyncio.Task[None] | None = None
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def _call(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(15)

    async def _start(self) -> str:
        server = ConsoleServer(self.hello, token=self.token, host="127.0.0.1", port=self.port,
                               vehicle_ids=self.ids, rate_hz=10.0)
        await server.start()
        self.server, self.port = server, server.port
        self._feeder = asyncio.create_task(self._feed())
        return server.url_with_token

    async def _feed(self) -> None:
        k = 0
        while self.server is not None:
            snap = synthetic_snapshot(self.t, self.ids)
            if k % 5 in (0, 2):
                self.server.offer(snap)
            else:
                self.server.offer_motion(snap.time_s, [v.position_ned_m for v in snap.vehicles],
                                         [v.velocity_ned_m_s for v in snap.vehicles])
            k += 1
            self.t += 0.1
            await asyncio.sleep(0.1)

    async def _stop(self) -> None:
        if self._feeder is not None:
            self._feeder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._feeder
        if self.server is not None:
            await self.server.close()
        self.server = self._feeder = None

    def start(self) -> str:
        """Serve; the URL with the token."""
        return str(self._call(self._start()))

    def stop(self) -> None:
        self._call(self._stop())

    def close(self) -> None:
        self.stop()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


def demo_mission(count: int) -> Mission:
    doc = read_yaml(MISSIONS / "demo.yaml")
    doc["vehicles"][0]["count"] = count
    if count > 6:
        doc["geofence"] = None  # the SITL's start grid of more vehicles reaches outside it
    return parse_mission(doc, MISSIONS / "demo.yaml")


@contextlib.contextmanager
def threaded_console(count: int, **hello_options: Any) -> Iterator[ThreadedConsole]:
    mission = demo_mission(count)
    console = ThreadedConsole(hello_message(mission, **hello_options), [v.id for v in mission.vehicles])
    try:
        yield console
    finally:
        console.close()
