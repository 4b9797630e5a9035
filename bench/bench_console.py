"""Benchmark: what the web console costs the control loop, 250 SITL vehicles at 20 Hz.

One flight (the bundled SITL as its own process, real time, as bench_fly flies it), then
alternating windows of ``--window`` seconds of flocking: console closed (no page, no
snapshot task: the controller as ``swarmctl fly`` runs without ``--web``) and console open
(the server, snapshots at 10 Hz, and a real page: Debian's headless Chromium, a separate
process, loading the console and drawing every snapshot). Per window, the tick start
jitter p99 (lateness against the absolute deadline) and the tick compute p99; the figure
is the median over open windows minus the median over closed ones, and each open window
against the closed windows beside it (paired: the machine's load drifts slowly).

    .venv/bin/python -m bench.bench_console --vehicles 250 --pairs 4 --window 10 [--unaligned]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_fly import bench_mission
from swarmctl.console.live import LiveConsole
from swarmctl.flight import Flight
from swarmctl.flight.sitl import SitlProcess, sitl_config
from swarmctl.link.clock import WallClock
from swarmctl.link.network import Network
from tests.system.harness import free_port_block

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--remote-debugging-port=0", "--window-size=1400,900"]
_CONSOLE_HZ = 10.0


# The other client: a process that reads the WebSocket and parses every message (what a
# page does before it draws), to tell the server's cost from a browser's on the same cores.
_WS_READER = """
import asyncio, json, sys
import aiohttp
async def main():
    async with aiohttp.ClientSession() as s, s.ws_connect(sys.argv[1]) as ws:
        async for msg in ws:
            json.loads(msg.data)
asyncio.run(main())
"""


@contextlib.asynccontextmanager
async def page(url: str, profile: Path, client: str = "chromium",
               nice: int = 0) -> AsyncIterator[asyncio.subprocess.Process]:
    """A client process on ``url``: headless Chromium showing the console, or a WebSocket reader."""
    prefix = ["nice", "-n", str(nice)] if nice else []
    if client == "chromium":
        argv = [CHROMIUM, *CHROMIUM_ARGS, f"--user-data-dir={profile}", url]
    else:
        ws_url = url.split("?")[0].replace("http://", "ws://").rstrip("/") + "/ws"
        argv = [sys.executable, "-c", _WS_READER, ws_url]
    proc = await asyncio.create_subprocess_exec(
        *prefix, *argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), 10)
        except TimeoutError:
            proc.kill()
            await proc.wait()


async def measure(n: int, pairs: int, window_s: float, rate_hz: float,
                  aligned: bool = True, client: str = "chromium", nice: int = 0) -> dict[str, Any]:
    base = free_port_block(n)
    mission = bench_mission(n, base, rate_hz)
    windows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        async with (
            Network(clock=WallClock(), heartbeat_hz=mission.ground_station.heartbeat_hz) as net,
            SitlProcess(sitl_config(mission), Path(tmp), ready_timeout_s=90.0),
        ):
            flight = Flight(mission, net)
            console = LiveConsole(mission, flight, port=0, rate_hz=_CONSOLE_HZ)
            url = await console.start()
            task = asyncio.create_task(flight.run())
            deadline = time.monotonic() + 180.0
            while not flight.loop.flocking:
                if time.monotonic() > deadline:
                    raise RuntimeError("the swarm was not flocking 180 s after the start")
                if task.done():
                    raise RuntimeError(f"flight ended before flocking: {task.result().stop_reason}")
                await asyncio.sleep(0.1)
            await asyncio.sleep(2.0)
            timing = flight.loop.timing
            gc_ms: list[float] = []
            gc_t0 = [0.0]

            def on_gc(phase: str, info: dict[str, Any]) -> None:
                if phase == "start":
                    gc_t0[0] = time.perf_counter()
                elif info["generation"] >= 1:
                    gc_ms.append((time.perf_counter() - gc_t0[0]) * 1e3)
            gc.callbacks.append(on_gc)

            async def window(open_: bool) -> dict[str, Any]:
                k0, pushed0 = len(timing.jitter_s), console.server.stats.pushed
                gc_ms.clear()
                cpu0, wall0 = time.process_time(), time.monotonic()
                await asyncio.sleep(window_s)
                cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
                if task.done():
                    raise RuntimeError(f"the flight ended during the benchmark: {task.result().stop_reason}")
                jitter = np.array(timing.jitter_s[k0:]) * 1e3
                compute = np.array(timing.compute_s[k0:]) * 1e3
                return {"open": open_, "ticks": int(jitter.size),
                        "jitter_p50_ms": float(np.percentile(jitter, 50)),
                        "jitter_p99_ms": float(np.percentile(jitter, 99)),
                        "compute_p99_ms": float(np.percentile(compute, 99)),
                        "controller_cpu": cpu,
                        "gc_max_ms": max(gc_ms, default=0.0), "gc_total_ms": sum(gc_ms),
                        "gc_count": len(gc_ms),
                        "pushed": console.server.stats.pushed - pushed0,
                        "pages": console.server.stats.pages}

            async def snapshots() -> None:  # as swarmctl fly --web takes them (commands/fly.py)
                period = 1.0 / _CONSOLE_HZ
                pause = period - 0.5 * flight.loop.period_s if aligned else period
                while True:
                    if aligned:
                        await flight.loop.after_next_tick()
                    console.update(flight.snapshot())
                    await asyncio.sleep(pause)

            for k in range(pairs):
                windows.append(await window(False))
                feeder = asyncio.create_task(snapshots())
                async with page(url, Path(tmp) / f"profile-{k}", client, nice):
                    for _ in range(200):  # the page connects (a few hundred ms) before measuring
                        if console.server.stats.pages:
                            break
                        await asyncio.sleep(0.05)
                    await asyncio.sleep(1.0)
                    windows.append(await window(True))
                feeder.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await feeder
                await asyncio.sleep(1.0)  # the page's process is gone
                shut, up = windows[-2], windows[-1]
                print(f"  pair {k + 1}: closed p99 {shut['jitter_p99_ms']:.2f} ms, open p99 "
                      f"{up['jitter_p99_ms']:.2f} ms; controller CPU {shut['controller_cpu']:.0%} / "
                      f"{up['controller_cpu']:.0%}; gc>=1 max {shut['gc_max_ms']:.1f} / "
                      f"{up['gc_max_ms']:.1f} ms, n {shut['gc_count']} / {up['gc_count']} "
                      f"({up['pushed']} snapshots pushed, {up['pages']} page)", flush=True)
            windows.append(await window(False))
            flight.request_stop("hold", reason="benchmark done")
            await asyncio.wait_for(task, 120.0)
            await console.close()
    closed = [w["jitter_p99_ms"] for w in windows if not w["open"]]
    opened = [w["jitter_p99_ms"] for w in windows if w["open"]]
    # each open window against the mean of the closed windows before and after it
    paired = [windows[2 * k + 1]["jitter_p99_ms"]
              - (windows[2 * k]["jitter_p99_ms"] + windows[2 * k + 2]["jitter_p99_ms"]) / 2
              for k in range(pairs)]
    return {"vehicles": n, "aligned": aligned, "client": client, "nice": nice, "windows": windows,
            "closed_p99_median_ms": statistics.median(closed),
            "open_p99_median_ms": statistics.median(opened),
            "change_p99_ms": statistics.median(opened) - statistics.median(closed),
            "paired_change_p99_ms": paired,
            "paired_change_median_ms": statistics.median(paired)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=250)
    p.add_argument("--pairs", type=int, default=4)
    p.add_argument("--window", type=float, default=10.0, help="seconds per window")
    p.add_argument("--rate", type=float, default=20.0, help="control rate, Hz")
    p.add_argument("--unaligned", action="store_true",
                   help="take snapshots on their own clock, not right after a control tick "
                        "(what swarmctl fly did before ControlLoop.after_next_tick)")
    p.add_argument("--client", choices=("chromium", "websocket"), default="chromium",
                   help="the open console's client: a Chromium page, or a process reading the "
                        "WebSocket (the server's cost without a browser's drawing on these cores)")
    p.add_argument("--nice", type=int, default=0, help="run the client at this niceness")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    r = asyncio.run(measure(args.vehicles, args.pairs, args.window, args.rate, not args.unaligned,
                           args.client, args.nice))
    print(f"{args.vehicles} vehicles: jitter p99 median closed {r['closed_p99_median_ms']:.2f} ms, "
          f"open {r['open_p99_median_ms']:.2f} ms, change {r['change_p99_ms']:+.2f} ms; paired "
          f"changes {', '.join(f'{x:+.2f}' for x in r['paired_change_p99_ms'])} "
          f"(median {r['paired_change_median_ms']:+.2f} ms)")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
