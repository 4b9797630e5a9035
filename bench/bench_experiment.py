"""Benchmark: the full reproduction (both scenarios, both schemes, 200 episodes each).

Not a test: prints wall time, episode-updates per second and the per-step cost, and
optionally writes them as JSON. Target (issue 3): under 60 s wall on 2 cores.

    .venv/bin/python bench/bench_experiment.py --workers 2 [--episodes 200] [--json bench.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from typing import Any

from swarmctl.experiment.runner import Cell, run_experiment
from swarmctl.experiment.spec import load_experiment

SCENARIOS = ("missions/paper-free.yaml", "missions/paper-obstacles.yaml")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--update", choices=("simultaneous", "sequential"), default=None)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    cells = [Cell("adaptive"), Cell("conventional")]
    rows: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    cpu_all = time.process_time()
    for path in SCENARIOS:
        spec = replace(load_experiment(path), episodes=args.episodes)
        if args.update is not None:
            spec = replace(spec, procedure=replace(spec.procedure, update=args.update))
        t0 = time.perf_counter()
        result = run_experiment(spec, cells, workers=args.workers)
        wall = time.perf_counter() - t0
        for c in result.cells:
            frames = sum(e.frames for e in c.episodes)
            rows.append(
                {
                    "scenario": spec.name,
                    "scheme": c.scheme,
                    "episodes": len(c.episodes),
                    "episode_updates": frames * spec.procedure.updates_per_frame,
                    "compactness": c.summary.compactness_mean,
                    "crashed": c.summary.crashed,
                    "capped": c.summary.capped,
                }
            )
        updates = sum(r["episode_updates"] for r in rows if r["scenario"] == spec.name)
        print(
            f"{spec.name:16s} {2 * args.episodes} episodes  {wall:6.1f} s wall  "
            f"{updates:9d} episode-updates  {1e6 * wall * args.workers / updates:6.1f} us/episode-update"
            f" (core time)"
        )
    wall_all = time.perf_counter() - t_all
    updates_all = sum(r["episode_updates"] for r in rows)
    print(
        f"total            {len(rows) * args.episodes} episodes  {wall_all:6.1f} s wall on "
        f"{args.workers} workers ({os.cpu_count()} CPUs); "
        f"{updates_all / wall_all:,.0f} episode-updates/s"
    )
    for r in rows:
        print(
            f"  {r['scenario']:16s} {r['scheme']:12s} compactness {r['compactness']:6.2f}  "
            f"crashed {r['crashed']:4d}  capped {r['capped']:3d}"
        )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(
                {
                    "wall_s": wall_all,
                    "workers": args.workers,
                    "cpus": os.cpu_count(),
                    "main_process_cpu_s": time.process_time() - cpu_all,
                    "rows": rows,
                },
                fh,
                indent=1,
            )


if __name__ == "__main__":
    main()
