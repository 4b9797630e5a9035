"""Benchmark: the controller flying N SITL vehicles at 20 Hz (not a test; figures for docs).

For each fleet size N the bundled SITL runs as a separate process (real time,
PX4 flavour, a grid 5 m apart) and the controller flies the full phase sequence
(connect, preflight, arm, take off, stream, OFFBOARD) in this process, then
flocks toward a far waypoint. Over ``--seconds`` of flocking it measures, from
the control loop's own figures: achieved setpoint rate per vehicle (median and
minimum over vehicles), tick start jitter p50/p99 (lateness against the absolute
deadline), tick compute time p50/p99, and the CPU share of one core used by the
controller process and by the SITL process (psutil).

    .venv/bin/python -m bench.bench_fly --vehicles 10,50,100,250 --seconds 20
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil  # type: ignore[import-untyped]

from swarmctl.flight import Flight
from swarmctl.flight.sitl import SitlProcess, sitl_config
from swarmctl.link.clock import WallClock
from swarmctl.link.network import Network
from swarmctl.mission import Mission, parse_mission
from tests.system.harness import free_port_block


def bench_mission(n: int, base_port: int, rate_hz: float, far_m: float = 5000.0) -> Mission:
    return parse_mission(bench_doc(n, base_port, rate_hz, far_m))


def bench_doc(n: int, base_port: int, rate_hz: float, far_m: float = 5000.0) -> dict[str, Any]:
    """The bench's mission document: ``n`` PX4 vehicles on a 5 m grid flying ``far_m`` north
    (5 km: about 28 minutes at the flock's 3 m/s)."""
    return {
        "name": f"bench-{n}",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "altitude_m": 10.0,
        "vehicles": [
            {"count": n, "id": "v{n}", "url": "udpin://127.0.0.1:{port}", "port": base_port, "system_id": 1}
        ],
        "waypoints": [{"name": "far", "north_m": far_m, "east_m": 0.0, "arrival_radius_m": 10.0}],
        "flocking": {
            "scheme": "adaptive",
            "perception_radius_m": 10.0,
            "separation_range_m": 6.0,
            "avoidance_range_m": 6.0,
            "max_speed_m_s": 3.0,
        },
        "control_rate_hz": rate_hz,
        # A loaded 2-core machine delays telemetry now and then: do not hold vehicles for it.
        "failsafe": {"stale_after_s": 3.0, "lost_after_s": 10.0},
        "phases": {
            "flock": {"timeout_s": 3600.0},
            "connect": {"timeout_s": 60.0},
            "preflight": {"timeout_s": 60.0},
            "takeoff": {"timeout_s": 60.0},
        },
        "end": "hold",
        "log": {"tlog": False, "trace": False, "summary": False},
        "sitl": {"speedup": 1.0, "layout": {"type": "grid", "spacing_m": 5.0}},
    }


async def measure(n: int, seconds: float, rate_hz: float) -> dict[str, float]:
    base = free_port_block(n)
    mission = bench_mission(n, base, rate_hz)
    me = psutil.Process()
    with tempfile.TemporaryDirectory() as tmp:
        async with (
            Network(clock=WallClock(), heartbeat_hz=mission.ground_station.heartbeat_hz) as net,
            SitlProcess(sitl_config(mission), Path(tmp), ready_timeout_s=60.0) as sitl,
        ):
            assert sitl.proc is not None
            sim = psutil.Process(sitl.proc.pid)
            flight = Flight(mission, net)
            task = asyncio.create_task(flight.run())
            while not flight.loop.flocking:
                if task.done():
                    raise RuntimeError(f"flight ended before flocking: {task.result().stop_reason}")
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)  # let the first flocking ticks settle
            if os.environ.get("BENCH_GC_FREEZE"):
                gc.collect()
                gc.freeze()
            timing = flight.loop.timing
            k0 = len(timing.jitter_s)
            sent0 = [fv.setpoints_sent for fv in flight.vehicles]
            gc_pauses: list[float] = []
            gc_t0 = [0.0]

            def on_gc(phase: str, info: dict[str, int]) -> None:
                if phase == "start":
                    gc_t0[0] = time.perf_counter()
                else:
                    gc_pauses.append(time.perf_counter() - gc_t0[0])

            gc.callbacks.append(on_gc)
            cpu0, sim_cpu0, wall0 = me.cpu_times(), sim.cpu_times(), time.monotonic()
            await asyncio.sleep(seconds)
            cpu1, sim_cpu1, wall1 = me.cpu_times(), sim.cpu_times(), time.monotonic()
            gc.callbacks.remove(on_gc)
            sent1 = [fv.setpoints_sent for fv in flight.vehicles]
            jitter = np.array(timing.jitter_s[k0:])
            compute = np.array(timing.compute_s[k0:])
            in_flock = [fv.status == "flocking" for fv in flight.vehicles]
            flocking = sum(in_flock)
            for fv in flight.vehicles:
                if fv.status != "flocking":
                    print(f"  {fv.spec.id}: {fv.status} in {fv.phase}: {fv.reason}", flush=True)
            for problem in net.problems:
                if "duplicate" in problem or "autopilot" in problem:
                    print(f"  {problem}", flush=True)
            flight.request_stop("hold", reason="benchmark done")
            await asyncio.wait_for(task, 120.0)
    wall = wall1 - wall0
    # Over the vehicles that flock: one that failed a phase gets no setpoints by design.
    rates = [(b - a) / wall for a, b, ok in zip(sent0, sent1, in_flock, strict=True) if ok]
    return {
        "vehicles": n,
        "flocking": flocking,
        "setpoint_hz_median": statistics.median(rates),
        "setpoint_hz_min": min(rates),
        "jitter_p50_ms": float(np.percentile(jitter, 50)) * 1e3,
        "jitter_p99_ms": float(np.percentile(jitter, 99)) * 1e3,
        "compute_p50_ms": float(np.percentile(compute, 50)) * 1e3,
        "compute_p99_ms": float(np.percentile(compute, 99)) * 1e3,
        "controller_cpu": (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall,
        "sitl_cpu": (sim_cpu1.user + sim_cpu1.system - sim_cpu0.user - sim_cpu0.system) / wall,
        "overruns": float(timing.overruns),
        "gc_pauses": float(len(gc_pauses)),
        "gc_pause_max_ms": max(gc_pauses, default=0.0) * 1e3,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", default="10,50,100,250")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rate", type=float, default=20.0, help="control rate, Hz")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    rows = []
    print(f"{'N':>5} {'flocking':>8} {'sp Hz med':>9} {'sp Hz min':>9} {'jit p50':>8} "
          f"{'jit p99':>8} {'cmp p50':>8} {'cmp p99':>8} {'ctl CPU':>7} {'sitl CPU':>8}")  # fmt: skip
    for n in (int(x) for x in args.vehicles.split(",")):
        r = asyncio.run(measure(n, args.seconds, args.rate))
        rows.append(r)
        print(f"{n:>5} {r['flocking']:>8} {r['setpoint_hz_median']:>9.2f} {r['setpoint_hz_min']:>9.2f} "
              f"{r['jitter_p50_ms']:>7.2f}m {r['jitter_p99_ms']:>7.2f}m {r['compute_p50_ms']:>7.2f}m "
              f"{r['compute_p99_ms']:>7.2f}m {r['controller_cpu']:>7.2f} {r['sitl_cpu']:>8.2f}",
              f"  (gc: {r['gc_pauses']:.0f} pauses, max {r['gc_pause_max_ms']:.1f} ms)",
              flush=True)  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
