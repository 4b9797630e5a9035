"""Benchmark: what the web console costs the control loop, 250 SITL vehicles at 20 Hz.

One flight (the bundled SITL as its own process, real time, as bench_fly flies it), then
alternating windows of ``--window`` seconds of flocking: console closed (the controller as
``swarmctl fly`` runs without ``--web``: its snapshot feed, 4 Hz snapshots for MQTT and the
view, nothing else) and console open (the same feed as ``swarmctl fly --web`` runs it:
4 Hz snapshots and motion frames between them, 10 Hz in all, the server and a client;
``--full-frames``: a full snapshot in every frame, as before motion frames). The
client (``--client``): ``chromium``, one headless Debian Chromium started before the first
window, with a tab on the console in each open window (drawing every snapshot);
``websocket``, a process reading and parsing every message (the server's own cost);
``burn``, no console at all and a process using 35 % of a core (the control: what any load
of a browser's size costs the loop on this machine). ``--nice``, ``--sched-idle`` and
``--client-cpus`` place the client below the controller or off its CPU.

Per window: tick start jitter p50/p95/p99 (lateness against the absolute deadline), tick
compute p99, the controller's CPU and its event-loop thread's run-queue wait (ready, not
running: /proc schedstat), the client's CPU, GC pauses. The figures: the median p99 over
open windows minus that over closed ones, and each open window against the mean of the
closed windows either side (paired: the machine's load drifts slowly). ``--blocks S``:
the client connected throughout, the feed switching every S seconds (the figure of
record in docs/performance.md, "Blocks").

    .venv/bin/python -m bench.bench_console --client websocket --blocks 2 --pairs 200 --settle 2
    .venv/bin/python -m bench.bench_console --client websocket --pairs 4 --window 20
    .venv/bin/python -m bench.bench_console --client chromium --pairs 3 --window 20 [--client-cpus 1]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any
from urllib.parse import quote

import aiohttp
import numpy as np
import psutil  # type: ignore[import-untyped]

from bench.bench_fly import bench_mission
from swarmctl.commands.fly import _CONSOLE_HZ, _SNAPSHOT_HZ  # swarmctl fly's rates
from swarmctl.console.live import LiveConsole
from swarmctl.flight import Flight
from swarmctl.flight.feed import snapshot_feed
from swarmctl.flight.sitl import SitlProcess, sitl_config
from swarmctl.link.clock import WallClock
from swarmctl.link.network import Network
from tests.system.harness import free_port_block

_FAR_M = 90_000.0  # the flock's waypoint north: 8 hours away, as bench/soak.py flies it
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--remote-debugging-port=0", "--window-size=1400,900"]


# The other client: a process that reads the WebSocket and parses every message (what a
# page does before it draws), to tell the server's cost from a browser's on the same cores.
_WS_READER = """
import asyncio, json, sys
import aiohttp
async def main():
    async with aiohttp.ClientSession() as s, s.ws_connect(sys.argv[1]) as ws:
        async for msg in ws:
            if msg.type == aiohttp.WSMsgType.BINARY:  # a motion frame: numbers, as the page reads them
                memoryview(msg.data).cast("B")
            else:
                json.loads(msg.data)
asyncio.run(main())
"""

# The control for both: no console at all, a process burning a browser's share of a core
# (35 ms of every 100 ms, on the snapshots' rhythm): what any such load costs the loop here.
_BURNER = """
import time
while True:
    t = time.monotonic()
    while time.monotonic() - t < 0.035:
        pass
    time.sleep(0.065)
"""


class Client:
    """The open console's client, on the same machine as the controller and the SITL.

    ``chromium``: one headless Chromium for the whole run, started (on about:blank) before the
    first window, so that its start-up is in no window; a window with the console open has a
    tab on the console (opened and closed through the DevTools HTTP endpoint), a closed window
    has none. ``websocket``: a process reading the WebSocket and parsing every message (what
    a page does before it draws), started and stopped per window.
    """

    def __init__(self, kind: str, profile: Path, nice: int = 0, idle: bool = False,
                 cpus: str | None = None) -> None:
        self.kind, self.profile = kind, profile
        self.prefix = ["nice", "-n", str(nice)] if nice else []
        if cpus:  # the client kept to these CPUs (taskset), the controller's scheduler free
            self.prefix = ["taskset", "-c", cpus, *self.prefix]
        if idle:  # SCHED_IDLE: runs only when no normal task wants the CPU
            self.prefix = ["chrt", "--idle", "0", *self.prefix]
        self.browser: asyncio.subprocess.Process | None = None
        self.devtools = ""
        self.reader: asyncio.subprocess.Process | None = None
        self.tab: str | None = None

    @property
    def pid(self) -> int | None:
        proc = self.browser or self.reader
        return None if proc is None else proc.pid

    async def start(self) -> None:
        if self.kind != "chromium":
            return
        self.browser = await asyncio.create_subprocess_exec(
            *self.prefix, CHROMIUM, *CHROMIUM_ARGS, f"--user-data-dir={self.profile}", "about:blank",
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        for _ in range(300):
            if port_file.exists() and port_file.read_text().strip():
                break
            await asyncio.sleep(0.1)
        else:
            raise RuntimeError("chromium did not open its DevTools port")
        self.devtools = f"http://127.0.0.1:{port_file.read_text().split()[0]}"

    async def open(self, url: str) -> None:
        if self.kind == "chromium":
            async with aiohttp.ClientSession() as s, s.put(
                    f"{self.devtools}/json/new?{quote(url, safe='')}") as r:
                self.tab = (await r.json())["id"]
            return
        ws_url = url.split("?")[0].replace("http://", "ws://").rstrip("/") + "/ws"
        argv = ["-c", _BURNER] if self.kind == "burn" else ["-c", _WS_READER, ws_url]
        self.reader = await asyncio.create_subprocess_exec(
            *self.prefix, sys.executable, *argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    async def close(self) -> None:
        if self.tab is not None:
            async with aiohttp.ClientSession() as s, s.get(f"{self.devtools}/json/close/{self.tab}"):
                pass
            self.tab = None
        if self.reader is not None:
            await _stop(self.reader)
            self.reader = None

    async def stop(self) -> None:
        await self.close()
        if self.browser is not None:
            await _stop(self.browser)
            self.browser = None


def _tree(root: int) -> list[Any]:
    """A process and all its descendants (psutil.Process); none if it is gone."""
    try:
        top = psutil.Process(root)
        return [top, *top.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _tree_cpu_s(root: int | None) -> float:
    """CPU time (user + system) of a process and all its descendants now (psutil)."""
    if root is None:
        return 0.0
    total = 0.0
    for proc in _tree(root):
        with contextlib.suppress(psutil.NoSuchProcess, psutil.AccessDenied):
            times = proc.cpu_times()
            total += times.user + times.system
    return total


def _runqueue_wait_s() -> float:
    """Time this process's main thread has spent ready to run but waiting for a CPU (Linux)."""
    try:
        fields = Path(f"/proc/self/task/{os.getpid()}/schedstat").read_text().split()
    except OSError:
        return float("nan")
    return int(fields[1]) / 1e9


@dataclass
class _Usage:
    """Readings (``now``) or their change over a stretch (``since``), seconds: wall clock,
    this process's CPU, its event-loop thread's run-queue wait, the client's CPU."""

    wall_s: float = 0.0
    cpu_s: float = 0.0
    wait_s: float = 0.0
    client_cpu_s: float = 0.0

    @classmethod
    def now(cls, client_pid: int | None) -> _Usage:
        return cls(time.monotonic(), time.process_time(), _runqueue_wait_s(), _tree_cpu_s(client_pid))

    def since(self, start: _Usage) -> _Usage:
        return _Usage(*(getattr(self, f.name) - getattr(start, f.name) for f in fields(self)))

    def __add__(self, other: _Usage) -> _Usage:
        return _Usage(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))

    @property
    def cpu(self) -> float:
        """This process's CPU as a share of one CPU."""
        return self.cpu_s / self.wall_s

    @property
    def client_cpu(self) -> float:
        return self.client_cpu_s / self.wall_s

    @property
    def wait_ms_per_s(self) -> float:
        return 1e3 * self.wait_s / self.wall_s


async def _stop(proc: asyncio.subprocess.Process) -> None:
    proc.terminate()
    try:
        await asyncio.wait_for(proc.wait(), 10)
    except TimeoutError:
        proc.kill()
        await proc.wait()


@contextlib.asynccontextmanager
async def _flocking(
        n: int, rate_hz: float, sitl_cpus: list[int] | None = None,
) -> AsyncIterator[tuple[Flight, LiveConsole, str, asyncio.Task[Any], Path]]:
    """A flight of ``n`` SITL vehicles flocking (2 s after it began), its console server up;
    the SITL's processes kept to ``sitl_cpus`` if given."""
    base = free_port_block(n)
    # bench_fly's 5 km are 28 minutes at 3 m/s: a long run reached them (the flight ended)
    mission = bench_mission(n, base, rate_hz, far_m=_FAR_M)
    with tempfile.TemporaryDirectory() as tmp:
        async with (
            Network(clock=WallClock(), heartbeat_hz=mission.ground_station.heartbeat_hz) as net,
            SitlProcess(sitl_config(mission), Path(tmp), ready_timeout_s=90.0) as sitl,
        ):
            if sitl_cpus is not None and sitl.proc is not None:
                for proc in _tree(sitl.proc.pid):
                    proc.cpu_affinity(sitl_cpus)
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
            yield flight, console, url, task, Path(tmp)
            flight.request_stop("hold", reason="benchmark done")
            await asyncio.wait_for(task, 120.0)
            await console.close()


async def _feed(flight: Flight, console: LiveConsole, web: bool, full_frames: bool = False) -> None:
    """swarmctl fly's snapshot feed (commands/fly.py), without ``--web`` or with it."""
    if not web:  # without --web: the snapshots MQTT and the view get, nothing else
        await snapshot_feed(flight, lambda s: None, snapshot_hz=_SNAPSHOT_HZ)
    elif full_frames:  # what --web did before motion frames: a snapshot every frame
        await snapshot_feed(flight, console.frame, snapshot_hz=_CONSOLE_HZ)
    else:
        await snapshot_feed(flight, console.frame, snapshot_hz=_SNAPSHOT_HZ, frame_hz=_CONSOLE_HZ)


class _Feeder:
    """The running feed task, swapped between closed (no --web) and open (--web)."""

    def __init__(self, flight: Flight, console: LiveConsole, full_frames: bool) -> None:
        self.flight, self.console, self.full_frames = flight, console, full_frames
        self.task: asyncio.Task[None] | None = None

    async def swap(self, web: bool) -> None:
        await self.stop()
        self.task = asyncio.create_task(_feed(self.flight, self.console, web, self.full_frames))

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
            self.task = None


def _pooled_change(closed: list[np.ndarray], opened: list[np.ndarray], paired: bool,
                   resamples: int = 2000) -> tuple[float, list[float]]:
    """p99 of every open tick minus p99 of every closed tick, and a 90 % bootstrap interval:
    over windows (each list resampled on its own), or, ``paired``, over pairs of adjacent
    blocks (the k-th closed and k-th open block drawn together)."""
    change = _p99_change(closed, opened)
    rng = np.random.default_rng(0)
    boot = []
    for _ in range(resamples):
        if paired:
            ks = rng.integers(0, len(opened), len(opened))
            a, b = [closed[k] for k in ks], [opened[k] for k in ks]
        else:
            a = [closed[i] for i in rng.integers(0, len(closed), len(closed))]
            b = [opened[i] for i in rng.integers(0, len(opened), len(opened))]
        boot.append(_p99_change(a, b))
    return change, [float(x) for x in np.percentile(boot, [5, 95])]


def _p99_change(closed: list[np.ndarray], opened: list[np.ndarray]) -> float:
    """p99 of every open tick minus p99 of every closed tick (ms)."""
    return float(np.percentile(np.concatenate(opened), 99) - np.percentile(np.concatenate(closed), 99))


class _GcWatch:
    """GC pauses of generation 1 and 2 (gc.callbacks), cleared per window."""

    def __init__(self) -> None:
        self.ms: list[float] = []
        self.full: list[float] = []  # generation 2 only
        self._t0 = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        elif info["generation"] >= 1:
            self.ms.append((time.perf_counter() - self._t0) * 1e3)
            if info["generation"] == 2:
                self.full.append(self.ms[-1])

    def clear(self) -> None:
        self.ms.clear()
        self.full.clear()

    def close(self) -> None:
        gc.callbacks.remove(self._on_gc)


async def measure(n: int, pairs: int, window_s: float, rate_hz: float, full_frames: bool = False,
                  client: str = "chromium", nice: int = 0, idle: bool = False,
                  cpus: str | None = None, settle_s: float = 3.0) -> dict[str, Any]:
    windows: list[dict[str, Any]] = []
    async with _flocking(n, rate_hz) as (flight, console, url, task, tmp):
        timing = flight.loop.timing
        gcw = _GcWatch()
        pooled: dict[bool, list[np.ndarray]] = {False: [], True: []}

        async def window(open_: bool) -> dict[str, Any]:
            k0, pushed0 = len(timing.jitter_s), console.server.stats.pushed
            motion0 = console.server.stats.motion_pushed
            gcw.clear()
            start = _Usage.now(browser.pid)
            await asyncio.sleep(window_s)
            used = _Usage.now(browser.pid).since(start)
            if task.done():
                raise RuntimeError(f"the flight ended during the benchmark: {task.result().stop_reason}")
            jitter = np.array(timing.jitter_s[k0:]) * 1e3
            compute = np.array(timing.compute_s[k0:]) * 1e3
            pooled[open_].append(jitter)
            return {"open": open_, "ticks": int(jitter.size),
                    "jitter_p50_ms": float(np.percentile(jitter, 50)),
                    "jitter_p95_ms": float(np.percentile(jitter, 95)),
                    "jitter_p99_ms": float(np.percentile(jitter, 99)),
                    "late_over_20ms": int((jitter > 20.0).sum()),
                    "compute_p99_ms": float(np.percentile(compute, 99)),
                    "controller_cpu": used.cpu,
                    "client_cpu": used.client_cpu,  # the browser's processes (or the reader)
                    # the event loop's thread ready to run but not running (its run queue)
                    "runqueue_wait_ms_per_s": used.wait_ms_per_s,
                    "gc_max_ms": max(gcw.ms, default=0.0), "gc_total_ms": sum(gcw.ms),
                    "gc_count": len(gcw.ms), "gc_full_count": len(gcw.full),
                    "gc_full_max_ms": max(gcw.full, default=0.0),
                    "gc_tracked_objects": len(gc.get_objects()),
                    "pushed": console.server.stats.pushed - pushed0,
                    "motion_pushed": console.server.stats.motion_pushed - motion0,
                    "pages": console.server.stats.pages}

        browser = Client(client, tmp / "profile", nice, idle, cpus)
        print(f"  flocking; starting the {client} client", flush=True)
        await browser.start()
        feeder = _Feeder(flight, console, full_frames)
        await feeder.swap(False)
        await asyncio.sleep(settle_s)  # the browser's start-up is over
        for _ in range(pairs):
            windows.append(await window(False))
            if client != "burn":  # burn: no console in either window
                await feeder.swap(True)
            print("  opening the console", flush=True)
            await browser.open(url)
            await _connected(console, client, url)
            await asyncio.sleep(settle_s)  # its first load and draws are over
            windows.append(await window(True))
            await browser.close()
            if client != "burn":
                await feeder.swap(False)
            await asyncio.sleep(settle_s)  # the page is gone
            shut, up = windows[-2], windows[-1]
            print(f"  pair {len(windows) // 2}: closed p95/p99 {shut['jitter_p95_ms']:.2f}/"
                  f"{shut['jitter_p99_ms']:.2f} ms, open {up['jitter_p95_ms']:.2f}/"
                  f"{up['jitter_p99_ms']:.2f} ms; controller CPU {shut['controller_cpu']:.0%} / "
                  f"{up['controller_cpu']:.0%}; client CPU {shut['client_cpu']:.0%} / "
                  f"{up['client_cpu']:.0%}; run-queue wait {shut['runqueue_wait_ms_per_s']:.0f} / "
                  f"{up['runqueue_wait_ms_per_s']:.0f} ms/s; gc>=1 max {shut['gc_max_ms']:.1f} / "
                  f"{up['gc_max_ms']:.1f} ms, n {shut['gc_count']} / {up['gc_count']} "
                  f"(full {shut['gc_full_count']} / {up['gc_full_count']}, tracked "
                  f"{up['gc_tracked_objects']}) "
                  f"({up['pushed']} snapshots and {up['motion_pushed']} motion frames pushed, "
                  f"{up['pages']} page)", flush=True)
        windows.append(await window(False))
        await feeder.stop()
        await browser.stop()
        gcw.close()
    closed = [w["jitter_p99_ms"] for w in windows if not w["open"]]
    opened = [w["jitter_p99_ms"] for w in windows if w["open"]]
    # each open window against the mean of the closed windows before and after it
    paired = [windows[2 * k + 1]["jitter_p99_ms"]
              - (windows[2 * k]["jitter_p99_ms"] + windows[2 * k + 2]["jitter_p99_ms"]) / 2
              for k in range(pairs)]
    # every tick of the open windows against every tick of the closed ones (short windows
    # alternating: the machine's drift falls on both), with a bootstrap over windows
    pooled_change, ci = _pooled_change(pooled[False], pooled[True], paired=False)
    return {"vehicles": n, "full_frames": full_frames, "client": client, "nice": nice, "sched_idle": idle,
            "client_cpus": cpus,
            "windows": windows,
            "pooled_p99_closed_ms": float(np.percentile(np.concatenate(pooled[False]), 99)),
            "pooled_p99_open_ms": float(np.percentile(np.concatenate(pooled[True]), 99)),
            "pooled_change_p99_ms": pooled_change, "pooled_change_p99_ci90_ms": ci,
            "closed_p99_median_ms": statistics.median(closed),
            "open_p99_median_ms": statistics.median(opened),
            "change_p99_ms": statistics.median(opened) - statistics.median(closed),
            "paired_change_p99_ms": paired,
            "paired_change_median_ms": statistics.median(paired),
            "paired_change_median_ci90_ms": median_ci90(paired)}


async def _connected(console: LiveConsole, client: str, url: str) -> None:
    """Until the client's page or reader is connected (a few hundred ms)."""
    for _ in range(200):
        if console.server.stats.pages or client == "burn":
            return
        await asyncio.sleep(0.05)
    raise RuntimeError(f"the {client} client never connected to {url}")


@dataclass
class _Side:
    """One condition of a ``--blocks`` run, closed or open: its blocks' ticks (ms), what
    they used, their GC pauses (generation >= 1, and generation 2 alone; ms)."""

    blocks: list[np.ndarray] = field(default_factory=list)
    used: _Usage = field(default_factory=_Usage)
    gc_ms: list[float] = field(default_factory=list)
    full_gc_ms: list[float] = field(default_factory=list)


async def measure_blocks(n: int, pairs: int, block_s: float, rate_hz: float, client: str = "websocket",
                         cpus: str | None = None, settle_s: float = 3.0,
                         guard_s: float = 0.3, sitl_cpus: list[int] | None = None) -> dict[str, Any]:
    """The client connected throughout; the feed alternates every ``block_s`` between
    closed (``swarmctl fly`` without ``--web``: 4 Hz snapshots, nothing pushed, the
    client idle) and open (``--web``: the server pushes 10 frames a second, the client
    reads or draws them); ``sitl_cpus``: the SITL kept to these CPUs (the controller's own
    affinity is the caller's). Blocks of a second or two put the machine's slow drift (the
    noise that 5-20 s windows carried, docs/performance.md) on both sides alike. The
    ``guard_s`` after each swap is in neither block: an open block's last snapshot may
    still be on its way (encoded, sent, parsed) when the next closed block begins."""
    sides = {False: _Side(), True: _Side()}
    async with _flocking(n, rate_hz, sitl_cpus) as (flight, console, url, task, tmp):
        timing = flight.loop.timing
        gcw = _GcWatch()
        browser = Client(client, tmp / "profile", cpus=cpus)
        await browser.start()
        feeder = _Feeder(flight, console, full_frames=False)
        await feeder.swap(True)
        await browser.open(url)
        await _connected(console, client, url)
        await asyncio.sleep(settle_s)  # the client's start-up and first draws are over
        pushed0, motion0 = console.server.stats.pushed, console.server.stats.motion_pushed
        print(f"  flocking, the {client} client connected: {pairs} pairs of {block_s:g} s blocks",
              flush=True)
        for k in range(2 * pairs):
            open_ = k % 2 == 1
            await feeder.swap(open_)
            await asyncio.sleep(guard_s)
            k0, start = len(timing.jitter_s), _Usage.now(browser.pid)
            gcw.clear()
            await asyncio.sleep(block_s)
            if task.done():  # keep what was measured: whole pairs, said to have ended early
                print(f"  the flight ended after {k // 2} pairs: {task.result().stop_reason}", flush=True)
                if open_:
                    sides[False].blocks.pop()
                break
            side = sides[open_]
            side.blocks.append(np.array(timing.jitter_s[k0:]) * 1e3)
            side.used += _Usage.now(browser.pid).since(start)
            side.gc_ms.extend(gcw.ms)
            side.full_gc_ms.extend(gcw.full)
            if open_ and (k // 2 + 1) % 25 == 0:
                so_far = _p99_change(sides[False].blocks, side.blocks)
                print(f"  {k // 2 + 1} pairs: pooled p99 change so far {so_far:+.2f} ms", flush=True)
        pushed = console.server.stats.pushed - pushed0
        motion = console.server.stats.motion_pushed - motion0
        await feeder.stop()
        await browser.stop()
        gcw.close()
    change, ci = _pooled_change(sides[False].blocks, sides[True].blocks, paired=True)
    shut, up = np.concatenate(sides[False].blocks), np.concatenate(sides[True].blocks)

    def each(value: Callable[[_Side], Any]) -> dict[str, Any]:  # {"False": closed, "True": open}
        return {str(o): value(sides[o]) for o in (False, True)}

    return {"vehicles": n, "client": client, "client_cpus": cpus, "sitl_cpus": sitl_cpus,
            "controller_cpus": sorted(os.sched_getaffinity(0)), "block_s": block_s, "guard_s": guard_s,
            "pairs": len(sides[True].blocks), "pairs_asked": pairs,
            "ticks_closed": int(shut.size), "ticks_open": int(up.size),
            "pooled_p50_closed_ms": float(np.percentile(shut, 50)),
            "pooled_p50_open_ms": float(np.percentile(up, 50)),
            "pooled_p99_closed_ms": float(np.percentile(shut, 99)),
            "pooled_p99_open_ms": float(np.percentile(up, 99)),
            "pooled_change_p99_ms": change, "pooled_change_p99_ci90_ms": ci,
            "controller_cpu": each(lambda side: side.used.cpu),
            "client_cpu": each(lambda side: side.used.client_cpu),
            "runqueue_wait_ms_per_s": each(lambda side: side.used.wait_ms_per_s),
            "gc_count": each(lambda side: len(side.gc_ms)),
            "gc_max_ms": each(lambda side: max(side.gc_ms, default=0.0)),
            "gc_full_count": each(lambda side: len(side.full_gc_ms)),
            "gc_full_max_ms": each(lambda side: max(side.full_gc_ms, default=0.0)),
            "snapshots_pushed": pushed, "motion_frames_pushed": motion,
            # every block's ticks (ms, to 10 us), for pooling runs (--pool)
            "blocks_ms": each(lambda side: [np.round(b, 2).tolist() for b in side.blocks])}


def pool(paths: list[str]) -> None:
    """Print the pooled p99 change over the pairs of blocks of several ``--blocks`` runs."""
    closed: list[np.ndarray] = []
    opened: list[np.ndarray] = []
    for path in paths:
        try:
            blocks = json.loads(Path(path).read_text())["blocks_ms"]
        except (OSError, ValueError, KeyError) as err:
            raise SystemExit(f"{path}: not a --blocks run's --json file ({err})") from None
        pairs = min(len(blocks["False"]), len(blocks["True"]))
        closed += [np.asarray(b) for b in blocks["False"][:pairs]]
        opened += [np.asarray(b) for b in blocks["True"][:pairs]]
    change, (lo, hi) = _pooled_change(closed, opened, paired=True)
    shut, up = np.concatenate(closed), np.concatenate(opened)
    print(f"{len(paths)} runs, {len(opened)} pairs of blocks ({shut.size} / {up.size} ticks): jitter p99 "
          f"closed {np.percentile(shut, 99):.2f} ms, open {np.percentile(up, 99):.2f} ms, change "
          f"{change:+.2f} ms (90 % CI over pairs {lo:+.2f} to {hi:+.2f})")


def median_ci90(values: list[float], resamples: int = 4000) -> list[float]:
    """A 90 % bootstrap interval of the median of ``values`` (resampled with replacement)."""
    rng = np.random.default_rng(1)
    arr = np.asarray(values, dtype=float)
    medians = np.median(arr[rng.integers(0, len(arr), (resamples, len(arr)))], axis=1)
    return [float(x) for x in np.percentile(medians, [5, 95])]


def _blocks_main(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``--blocks``: check the options, place the processes, run, print (and write --json)."""
    if args.client == "burn" or args.full_frames or args.nice or args.sched_idle:
        p.error("--blocks runs the websocket or chromium client, motion frames, default niceness")
    sitl_cpus = None
    if args.controller_cpu is not None:
        cpus = os.sched_getaffinity(0)
        if args.controller_cpu not in cpus or len(cpus) < 2:
            p.error(f"--controller-cpu {args.controller_cpu}: this process may run on CPUs "
                    f"{sorted(cpus)}; it needs one of them and another for the SITL")
        sitl_cpus = sorted(cpus - {args.controller_cpu})
        os.sched_setaffinity(0, {args.controller_cpu})  # before any thread: they inherit it
        args.client_cpus = args.client_cpus or ",".join(map(str, sitl_cpus))
    b = asyncio.run(measure_blocks(args.vehicles, args.pairs, args.blocks, args.rate, args.client,
                                   args.client_cpus, args.settle, args.guard, sitl_cpus))
    print(f"{args.vehicles} vehicles, {b['pairs']} pairs of {args.blocks:g} s blocks "
          f"({b['ticks_closed']} / {b['ticks_open']} ticks): jitter p50 closed "
          f"{b['pooled_p50_closed_ms']:.2f} ms, open {b['pooled_p50_open_ms']:.2f} ms; p99 closed "
          f"{b['pooled_p99_closed_ms']:.2f} ms, open {b['pooled_p99_open_ms']:.2f} ms, change "
          f"{b['pooled_change_p99_ms']:+.2f} ms (90 % CI over pairs "
          f"{b['pooled_change_p99_ci90_ms'][0]:+.2f} to {b['pooled_change_p99_ci90_ms'][1]:+.2f}); "
          f"controller CPU {b['controller_cpu']['False']:.1%} / {b['controller_cpu']['True']:.1%}; "
          f"client CPU {b['client_cpu']['False']:.1%} / {b['client_cpu']['True']:.1%}; run-queue "
          f"wait {b['runqueue_wait_ms_per_s']['False']:.0f} / "
          f"{b['runqueue_wait_ms_per_s']['True']:.0f} ms/s; GC (generation >= 1) "
          f"{b['gc_count']['False']} / {b['gc_count']['True']}, max {b['gc_max_ms']['False']:.1f} / "
          f"{b['gc_max_ms']['True']:.1f} ms, full {b['gc_full_count']['False']} / "
          f"{b['gc_full_count']['True']}; {b['snapshots_pushed']} snapshots and "
          f"{b['motion_frames_pushed']} motion frames pushed")
    if args.json:
        Path(args.json).write_text(json.dumps(b, indent=2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=250)
    p.add_argument("--pairs", type=int, default=4)
    p.add_argument("--window", type=float, default=10.0, help="seconds per window")
    p.add_argument("--rate", type=float, default=20.0, help="control rate, Hz")
    p.add_argument("--full-frames", action="store_true",
                   help="the console open: a full snapshot in every 10 Hz frame (what swarmctl fly "
                        "--web sent before motion frames)")
    p.add_argument("--client", choices=("chromium", "websocket", "burn"), default="chromium",
                   help="the open console's client: a Chromium page, or a process reading the "
                        "WebSocket (the server's cost without a browser's drawing on these cores); "
                        "burn: no console, a process using 35%% of a core (the control)")
    p.add_argument("--nice", type=int, default=0, help="run the client at this niceness")
    p.add_argument("--sched-idle", action="store_true",
                   help="run the client under SCHED_IDLE (chrt --idle): only on CPU time nothing "
                        "else wants")
    p.add_argument("--settle", type=float, default=3.0,
                   help="seconds after a client opens or closes before the next window")
    p.add_argument("--client-cpus", help="keep the client to these CPUs (taskset -c), e.g. 1")
    p.add_argument("--blocks", type=float, metavar="SECONDS",
                   help="the client connected throughout, the feed alternating closed/open every "
                        "SECONDS (--pairs pairs of blocks; --window and --settle between windows "
                        "then unused; websocket or chromium)")
    p.add_argument("--guard", type=float, default=0.3,
                   help="with --blocks: seconds after each swap counted in neither block")
    p.add_argument("--controller-cpu", type=int, metavar="K",
                   help="with --blocks: the controller (this process) on CPU K alone, the SITL and "
                        "the client on the others (a ground station whose loop has a CPU of its own)")
    p.add_argument("--pool", nargs="+", metavar="JSON",
                   help="no flight: the pooled p99 change over the pairs of blocks of these --blocks "
                        "runs' --json files together (bootstrap over all their pairs)")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.pool:
        pool(args.pool)
        return
    if args.controller_cpu is not None and not args.blocks:
        p.error("--controller-cpu goes with --blocks")
    if args.blocks:
        _blocks_main(p, args)
        return
    r = asyncio.run(measure(args.vehicles, args.pairs, args.window, args.rate, args.full_frames,
                           args.client, args.nice, args.sched_idle, args.client_cpus, args.settle))
    print(f"{args.vehicles} vehicles: jitter p99 median closed {r['closed_p99_median_ms']:.2f} ms, "
          f"open {r['open_p99_median_ms']:.2f} ms, change {r['change_p99_ms']:+.2f} ms; paired "
          f"changes {', '.join(f'{x:+.2f}' for x in r['paired_change_p99_ms'])} "
          f"(median {r['paired_change_median_ms']:+.2f} ms, 90 % CI over pairs "
          f"{r['paired_change_median_ci90_ms'][0]:+.2f} to {r['paired_change_median_ci90_ms'][1]:+.2f}); "
          f"pooled ticks p99 closed "
          f"{r['pooled_p99_closed_ms']:.2f} ms, open {r['pooled_p99_open_ms']:.2f} ms, change "
          f"{r['pooled_change_p99_ms']:+.2f} ms (90 % CI over windows "
          f"{r['pooled_change_p99_ci90_ms'][0]:+.2f} to {r['pooled_change_p99_ci90_ms'][1]:+.2f})")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
