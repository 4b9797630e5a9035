"""Benchmark of the telemetry path's cost on the control loop, for 10 / 50 / 100 / 250 vehicles.

Per case: median cost of one call of what the controller does every tick —
``MqttBridge.offer`` (rate-limited: mostly a rejection), ``SwarmView.update`` (live
table, redrawn at 4 Hz, and plain lines), ``SummaryAccumulator.observe``,
``TraceRecorder.on_tick``, ``TlogWriter.write`` per frame — and the MQTT bridge's
sustained publish rate (snapshots/s and messages/s) against a real mosquitto
started on a free loopback port. Prints a table and optionally writes JSON.

    python -m bench.bench_telemetry [--sizes 10,50,100,250] [--json bench/results/telemetry.json]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import shutil
import socket
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from rich.console import Console

from swarmctl.flocking import FlockParams, compute
from swarmctl.mission.schema import MqttSpec
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.mqtt import MqttBridge
from swarmctl.telemetry.recorder import TlogWriter, TraceRecorder
from swarmctl.telemetry.summary import SummaryAccumulator
from swarmctl.telemetry.view import SwarmView


def snapshot(n: int, t: float, rng: np.random.Generator) -> SwarmSnapshot:
    pos = rng.uniform(0, 5 * np.sqrt(n), size=(n, 2))
    vehicles = tuple(
        VehicleSnapshot(f"v{i}", i + 1, "flock", "OFFBOARD", True,
                        (float(pos[i, 0]), float(pos[i, 1]), -10.0), (1.0, 2.0, 0.0),
                        neighbour_count=5, link_quality=0.99, heartbeat_age_s=0.3)
        for i in range(n)
    )
    return SwarmSnapshot(t, t, vehicles, compactness_m=12.0, waypoint_index=0,
                         waypoint_count=2, phase="flock")


def median_us(fn: Callable[[int], object], calls: int) -> float:
    times = []
    for k in range(calls):
        t0 = time.perf_counter()
        fn(k)
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def mqtt_rate(n: int, port: int, seconds: float) -> dict[str, float]:
    """Offer a due snapshot every loop turn for ``seconds``; count what reached the broker."""
    spec = MqttSpec(host="127.0.0.1", port=port, topic_prefix="bench", rate_hz=1000.0)
    rng = np.random.default_rng(0)
    snaps = [snapshot(n, 0.0, rng) for _ in range(4)]
    async with MqttBridge(spec, [v.vehicle_id for v in snaps[0].vehicles]) as bridge:
        await asyncio.wait_for(bridge.connected.wait(), 10)
        start = time.perf_counter()
        k = 0
        while time.perf_counter() - start < seconds:
            s = snaps[k % 4]
            bridge.offer(SwarmSnapshot(k * 0.01, k * 0.01, s.vehicles))
            k += 1
            await asyncio.sleep(0)
        elapsed = time.perf_counter() - start
        stats = bridge.stats
    return {"snapshots_per_s": stats.published / elapsed,
            "messages_per_s": stats.messages / elapsed,
            "dropped_share": stats.dropped / max(1, stats.accepted)}


async def ticker(seconds: float, on_tick: Callable[[int], object]) -> list[float]:
    """A 20 Hz loop on absolute deadlines, like the control loop; returns each tick's
    lateness, then this process's CPU share (% of one core) over the run."""
    loop = asyncio.get_running_loop()
    late_s: list[float] = []
    start = loop.time()
    cpu0 = time.process_time()
    for k in range(int(seconds * 20)):
        due = start + k * 0.05
        await asyncio.sleep(max(0.0, due - loop.time()))
        late_s.append(loop.time() - due)
        on_tick(k)
    late_s.append(100.0 * (time.process_time() - cpu0) / (loop.time() - start))
    return late_s


def late_figures(prefix: str, late_s: list[float]) -> dict[str, float]:
    late = np.array(late_s[:-1]) * 1e3
    cpu_pct = late_s[-1]  # ticker() appends the process's CPU share last
    return {f"{prefix}_p50_ms": float(np.percentile(late, 50)),
            f"{prefix}_p99_ms": float(np.percentile(late, 99)),
            f"{prefix}_max_ms": float(late.max()),
            f"{prefix}_cpu_pct": cpu_pct}


async def mqtt_stall(n: int, port: int, seconds: float, rate_hz: float) -> dict[str, float]:
    """A 20 Hz ticker offering snapshots (published at ``rate_hz``): how late are its ticks,
    compared with the same ticker alone?"""
    spec = MqttSpec(host="127.0.0.1", port=port, topic_prefix="bench", rate_hz=rate_hz)
    rng = np.random.default_rng(0)
    snap = snapshot(n, 0.0, rng)
    alone = await ticker(seconds, lambda k: None)
    async with MqttBridge(spec, [v.vehicle_id for v in snap.vehicles]) as bridge:
        await asyncio.wait_for(bridge.connected.wait(), 10)
        with_mqtt = await ticker(seconds, lambda k: bridge.offer(
            SwarmSnapshot(k * 0.05, k * 0.05, snap.vehicles)))
    one = replace(spec, vehicle_topics=False)
    async with MqttBridge(one, [v.vehicle_id for v in snap.vehicles]) as bridge:
        await asyncio.wait_for(bridge.connected.wait(), 10)
        with_one = await ticker(seconds, lambda k: bridge.offer(
            SwarmSnapshot(k * 0.05, k * 0.05, snap.vehicles)))
    view = SwarmView("bench", console=Console(file=io.StringIO(), force_terminal=True,
                                              width=160, height=50))
    with view:
        with_view = await ticker(seconds, lambda k: view.update(
            SwarmSnapshot(k * 0.05, k * 0.05, snap.vehicles)))
    return {**late_figures("tick_late_alone", alone), **late_figures("tick_late_mqtt", with_mqtt),
            **late_figures("tick_late_mqtt_one_msg", with_one),
            **late_figures("tick_late_view", with_view)}


def run_case(n: int, calls: int, mqtt_port: int | None, tmp: Path) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    snaps = [snapshot(n, 0.05 * k, rng) for k in range(calls)]
    row: dict[str, Any] = {"vehicles": n}

    spec = MqttSpec(host="127.0.0.1", port=1, topic_prefix="bench", rate_hz=2.0)
    bridge = MqttBridge(spec, [f"v{i}" for i in range(n)])
    row["offer_us"] = median_us(lambda k: bridge.offer(snaps[k]), calls)

    live = SwarmView("bench", console=Console(file=io.StringIO(), force_terminal=True,
                                              width=160, height=50))
    with live:
        row["view_live_us"] = median_us(lambda k: live.update(snaps[k]), calls)
    # one full redraw (what happens 4 times a second)
    every = SwarmView("bench", refresh_hz=1e9, console=Console(
        file=io.StringIO(), force_terminal=True, width=160, height=50))
    with every:
        row["view_redraw_us"] = median_us(lambda k: every.update(snaps[k]), calls // 4)
    plain = SwarmView("bench", stream=io.StringIO())
    row["view_plain_us"] = median_us(lambda k: plain.update(snaps[k]), calls)

    acc = SummaryAccumulator("bench")
    row["summary_observe_us"] = median_us(lambda k: acc.observe(snaps[k]), calls)

    params = FlockParams.with_d_min_ratio(perception_radius=12.0, separation_range=8.0,
                                          avoidance_range=8.0, max_speed=3.0)
    pos = np.array([v.position_ned_m for v in snaps[0].vehicles])
    out = compute(pos[:, :2], np.zeros((n, 2)), np.zeros((0, 2)), np.array([100.0, 0.0]), params)
    tick = SimpleNamespace(time_s=0.0, position_ned_m=pos, velocity_ned_m_s=np.zeros((n, 3)),
                           active=np.ones(n, bool), output=out, target_ne_m=np.array([100.0, 0]))
    # back to back, ticks come faster than the writer thread compresses them: wait for it
    # rather than drop (in flight, 20 ticks a second leave it idle most of the time)
    rec = TraceRecorder([f"v{i}" for i in range(n)], drop_when_behind=False)
    row["trace_tick_us"] = median_us(lambda k: rec.on_tick(tick), calls)
    rec.close()

    frame = bytes(range(50))  # a SET_POSITION_TARGET_LOCAL_NED is 53 bytes in MAVLink 2
    with TlogWriter(tmp / f"bench-{n}.tlog") as tlog:
        row["tlog_frame_us"] = median_us(lambda k: tlog.write(frame, 1.7e9 + k * 1e-4), calls)
    if mqtt_port is not None:
        row.update(asyncio.run(mqtt_rate(n, mqtt_port, seconds=2.0)))
        row.update(asyncio.run(mqtt_stall(n, mqtt_port, seconds=3.0, rate_hz=2.0)))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,50,100,250")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    mosquitto = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        port = free_port()
        (tmp / "m.conf").write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\n")
        broker = subprocess.Popen([mosquitto, "-c", str(tmp / "m.conf")],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(0.3)
            rows = [run_case(int(n), args.calls, port, tmp) for n in args.sizes.split(",")]
        finally:
            broker.terminate()
            broker.wait(timeout=5)
    cols = list(rows[0])
    width = max(len(c) for c in cols)
    for c in cols:  # one row per figure, one column per swarm size
        print(f"{c:<{width}}  " + "  ".join(f"{r.get(c, float('nan')):>9.1f}" for r in rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
