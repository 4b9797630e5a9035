"""Benchmark of swarmctl.flocking.compute: median time per call.

Cases (2-D, paper parameters, a flock-like density of about 6 neighbours within
the perception radius): N = 10, 100, 1000, 10000 vehicles with 50 obstacle points;
dense vs tree neighbour search around the switch-over; and a batch of 200
episodes x 10 drones x 300 obstacle points. Prints a table and writes JSON.

    python -m bench.bench_flocking [--repeat 7] [--json bench/results/flocking.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from swarmctl.flocking import FlockParams, SearchMethod, compute

PARAMS = FlockParams.paper()
NEIGHBOURS = 6.0


def flock(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    area_per_drone = math.pi * PARAMS.perception_radius**2 / NEIGHBOURS
    side = math.sqrt(n * area_per_drone)
    pos = rng.uniform(0, side, size=(n, 2))
    vel = rng.normal(0, 0.5, size=(n, 2))
    return pos, vel


def median_s(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeat):
        inner = 1
        while True:
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            dt = time.perf_counter() - t0
            if dt > 0.05 or inner >= 64:
                break
            inner *= 4
        times.append(dt / inner)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rows: list[dict[str, object]] = []

    for n in (10, 100, 1000, 10000):
        pos, vel = flock(n, rng)
        obstacles = rng.uniform(0, pos.max(), size=(50, 2))
        target = np.array([pos.max() * 1.5, pos.max() * 1.5])
        sec = median_s(functools.partial(compute, pos, vel, obstacles, target, PARAMS), args.repeat)
        out = compute(pos, vel, obstacles, target, PARAMS)
        rows.append({"case": f"N={n}", "search": "auto", "ms": sec * 1e3,
                     "mean_neighbours": float(out.neighbour_count.mean())})

    for n in (32, 64, 96, 128, 256):
        pos, vel = flock(n, rng)
        target = np.array([1e4, 1e4])
        methods: tuple[SearchMethod, ...] = ("dense", "tree")
        for method in methods:
            call = functools.partial(compute, pos, vel, None, target, PARAMS, neighbour_search=method)
            sec = median_s(call, args.repeat)
            rows.append({"case": f"N={n}", "search": method, "ms": sec * 1e3})

    b_pos = rng.uniform(0, 200, size=(200, 10, 2))
    b_vel = rng.normal(0, 0.5, size=(200, 10, 2))
    b_obs = rng.uniform(0, 1200, size=(200, 300, 2))
    target = np.array([1150.0, 650.0])
    sec = median_s(functools.partial(compute, b_pos, b_vel, b_obs, target, PARAMS), args.repeat)
    rows.append({"case": "batch 200 x N=10 x K=300", "search": "auto", "ms": sec * 1e3})

    print(f"{'case':<28} {'search':<6} {'median ms/call':>15}")
    for r in rows:
        print(f"{r['case']:<28} {r['search']:<6} {r['ms']:>15.3f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
