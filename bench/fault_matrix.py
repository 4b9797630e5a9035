"""The fault matrix: the flock on bad links, measured by ground truth (not a test; figures for docs).

Each cell is one link and sensing condition: one-way latency, jitter, packet loss
(both directions, every vehicle), GPS noise (time-correlated: first-order
Gauss-Markov, 5 s correlation time) and wind. For each cell and scheme:

- SITL cells fly ``missions/demo.yaml``'s geometry with 8 PX4 vehicles against the
  bundled SITL over real loopback UDP (in this process, at the SITL's speed-up);
  collisions are the SITL's crash events, the minimum separation is the smallest
  true distance between two airborne vehicles, sampled every 50 ms of sim time
  from the SITL's ground truth, never the controller's view;
- fast-time cells (``--fast``: as well, ``--fast-only``: only them) run the same
  condition through ``swarmctl experiment``'s link and sensing model on
  ``missions/fault-matrix.yaml``, ``--episodes`` episodes per cell and scheme,
  guard on and (comparison columns) off: ``bench/fault_matrix_fast.py``.

    .venv/bin/python -m bench.fault_matrix
    .venv/bin/python -m bench.fault_matrix --cells baseline,lat500 --schemes adaptive   # a few cells
    .venv/bin/python -m bench.fault_matrix --fast-only --episodes 100 --workers 2       # fast time
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl_sim.simulator import Simulator
from swarmctl.flight import Flight, FlightReport
from swarmctl.mission import Mission
from tests.system.harness import fly_against_sitl, load_on_free_ports

__all__ = ["CELLS", "Cell", "SitlOutcome", "fly_cell"]


@dataclass(frozen=True)
class Cell:
    name: str
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    gps_noise_m: float = 0.0
    wind_m_s: float = 0.0

    def describe(self) -> str:
        return (f"{self.latency_ms:g} ms, jitter {self.jitter_ms:g} ms, loss {self.loss:.0%}, "
                f"GPS {self.gps_noise_m:g} m, wind {self.wind_m_s:g} m/s")  # fmt: skip


# One factor at a time from a clean link, then the bad combinations real radios give.
CELLS: tuple[Cell, ...] = (
    Cell("baseline"),
    Cell("lat150", latency_ms=150),
    Cell("lat300", latency_ms=300),
    Cell("lat500", latency_ms=500),
    Cell("lat1000", latency_ms=1000),
    Cell("jit200", latency_ms=200, jitter_ms=200),
    Cell("jit800", latency_ms=200, jitter_ms=800),
    Cell("loss10", loss=0.10),
    Cell("loss30", loss=0.30),
    Cell("loss50", loss=0.50),
    Cell("gps1", gps_noise_m=1.0),
    Cell("gps2", gps_noise_m=2.0),
    Cell("wind5", wind_m_s=5.0),
    Cell("radio", latency_ms=300, jitter_ms=200, loss=0.10, gps_noise_m=1.0, wind_m_s=5.0),
    Cell("worst", latency_ms=500, jitter_ms=800, loss=0.30, gps_noise_m=2.0, wind_m_s=5.0),
)
GPS_CORRELATION_S = 5.0
# Sim seconds the flock may take to the last waypoint: at 1 s latency the guard slows it
# to about 12 minutes (28 s on a clean link).
FLOCK_TIMEOUT_S = 900.0
SAMPLE_S = 0.05  # sim seconds between ground-truth separation samples


@dataclass
class SitlOutcome:
    cell: str
    scheme: str
    collisions: int
    min_separation_m: float
    guard_interventions: int
    arrived: int
    vehicles: int
    completed: bool
    time_to_last_waypoint_s: float | None
    exit_status: int
    wall_s: float


def cell_mission(cell: Cell, scheme: str, speedup: float) -> Mission:
    """demo.yaml with 8 vehicles, ``scheme``, telemetry age limits above the cell's worst age."""
    worst_age_s = (cell.latency_ms + cell.jitter_ms) / 1000.0
    return load_on_free_ports(
        "demo.yaml",
        vehicles=[{"count": 8, "id": "px4-{n}", "url": "udpin://127.0.0.1:{port}", "port": 14540,
                   "system_id": 1}],
        flocking={"scheme": scheme, "perception_radius_m": 12.0, "separation_range_m": 8.0,
                  "avoidance_range_m": 8.0, "max_speed_m_s": 5.0},
        failsafe={"stale_after_s": max(1.0, worst_age_s + 1.0), "lost_after_s": max(5.0, worst_age_s + 4.0),
                  "min_separation_m": 1.0},
        phases={"flock": {"timeout_s": FLOCK_TIMEOUT_S}, "takeoff": {"timeout_s": 40.0, "retries": 3},
                "mode": {"timeout_s": 8.0, "retries": 5}, "arm": {"timeout_s": 8.0, "retries": 5},
                "preflight": {"timeout_s": 30.0}, "connect": {"timeout_s": 30.0}},
        log={"tlog": False, "trace": False, "summary": False},
        sitl={"speedup": speedup, "layout": {"type": "grid", "spacing_m": 4.0}},
    )  # fmt: skip


def _faults(cell: Cell) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if cell.latency_ms or cell.jitter_ms or cell.loss:
        out.append({"kind": "link", "latency_ms": cell.latency_ms, "jitter_ms": cell.jitter_ms,
                    "loss_fraction": cell.loss})  # fmt: skip
    if cell.gps_noise_m:
        out.append({"kind": "gps_noise", "std_m": cell.gps_noise_m, "correlation_s": GPS_CORRELATION_S})
    return out


def _min_airborne_distance(sim: Simulator) -> float:
    p = np.asarray(sim.positions_ned_m, dtype=np.float64)
    up = np.array([not sim.truth(ap.system_id).crashed and -p[i, 2] > 1.0
                   for i, ap in enumerate(sim.autopilots)])  # fmt: skip
    q = p[up]
    if len(q) < 2:
        return math.inf
    d = np.linalg.norm(q[:, None, :] - q[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(d.min())


async def fly_cell(cell: Cell, scheme: str, *, speedup: float = 4.0, seed: int = 1) -> SitlOutcome:
    mission = cell_mission(cell, scheme, speedup)
    closest = [math.inf]

    async def watch(flight: Flight, sim: Simulator) -> None:
        while True:
            closest[0] = min(closest[0], _min_airborne_distance(sim))
            await asyncio.sleep(SAMPLE_S / speedup)

    overrides: dict[str, Any] = {"faults": _faults(cell), "seed": seed,
                                 "wind_ned_m_s": [cell.wind_m_s, 0.0, 0.0]}  # fmt: skip
    t0 = time.monotonic()
    report, sim, _ = await fly_against_sitl(mission, timeout_s=1200.0, during=watch, sitl_overrides=overrides)
    return _outcome(cell, scheme, report, sim, closest[0], time.monotonic() - t0)


def _outcome(
    cell: Cell, scheme: str, report: FlightReport, sim: Simulator, closest: float, wall_s: float
) -> SitlOutcome:
    interventions = sum(int(getattr(v, "guard_interventions", 0)) for v in report.vehicles)
    return SitlOutcome(
        cell=cell.name,
        scheme=scheme,
        collisions=len(sim.events),
        min_separation_m=closest,
        guard_interventions=interventions,
        arrived=sum(v.arrived for v in report.vehicles),
        vehicles=len(report.vehicles),
        completed=report.completed,
        time_to_last_waypoint_s=report.flock_duration_s if report.completed else None,
        exit_status=report.exit_status,
        wall_s=wall_s,
    )


def sitl_table(rows: Sequence[SitlOutcome]) -> str:
    by = {c.name: c for c in CELLS}
    head = ("cell", "condition", "scheme", "collisions", "min true separation", "guard interventions",
            "arrived", "time to last waypoint", "exit")  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        t = "-" if r.time_to_last_waypoint_s is None else f"{r.time_to_last_waypoint_s:.1f} s"
        sep = "-" if math.isinf(r.min_separation_m) else f"{r.min_separation_m:.2f} m"
        lines.append(
            f"| {r.cell} | {by[r.cell].describe()} | {r.scheme} | {r.collisions} | {sep} | "
            f"{r.guard_interventions} | {r.arrived}/{r.vehicles} | {t} | {r.exit_status} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells", default=",".join(c.name for c in CELLS), help="comma-separated cell names")
    p.add_argument("--schemes", default="adaptive,conventional")
    p.add_argument("--speedup", type=float, default=4.0, help="SITL speed-up (sim seconds per second)")
    p.add_argument("--json", help="also write the rows here (SITL cells)")
    p.add_argument("--doc", help="write the tables into this page's fault-matrix blocks")
    p.add_argument("--fast", action="store_true", help="also run the fast-time cells")
    p.add_argument("--fast-only", action="store_true", help="only the fast-time cells (no SITL)")
    p.add_argument("--episodes", type=int, default=100, help="fast-time episodes per cell and scheme")
    p.add_argument("--workers", type=int, default=2, help="fast-time worker processes (1 = in this process)")
    p.add_argument("--no-guard-off", action="store_true", help="fast time: skip the guard-off comparison")
    p.add_argument("--fast-json", help="also write the fast-time rows here")
    p.add_argument("--fast-set", action="append", default=[], metavar="KEY=VALUE",
                   help="fast time: one more scenario setting, as swarmctl experiment --set")  # fmt: skip
    args = p.parse_args(argv)
    names = args.cells.split(",")
    unknown = set(names) - {c.name for c in CELLS}
    if unknown:
        print(f"fault_matrix: unknown cell(s) {sorted(unknown)}", file=sys.stderr)
        return 2
    schemes = args.schemes.split(",")
    if set(schemes) - {"adaptive", "conventional"}:
        print(f"fault_matrix: unknown scheme(s) in {args.schemes!r}", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.workers < 1:
        print("fault_matrix: --episodes and --workers must be at least 1", file=sys.stderr)
        return 2
    cells = [c for c in CELLS if c.name in names]
    if not args.fast_only:
        _sitl_main(cells, schemes, args)
    if args.fast or args.fast_only:
        _fast_main(cells, schemes, args)
    return 0


def _fast_main(cells: Sequence[Cell], schemes: Sequence[str], args: argparse.Namespace) -> None:
    from bench.fault_matrix_fast import fast_table, progress_line, run_fast_cells

    t0 = time.monotonic()
    rows = run_fast_cells(cells, schemes, episodes=args.episodes, workers=args.workers,
                          guard_off=not args.no_guard_off, overrides=args.fast_set,
                          on_row=lambda r: print(progress_line(r), flush=True))  # fmt: skip
    wall = time.monotonic() - t0
    print()
    print(fast_table(rows), end="")
    print(f"\nfast time: {len(rows)} rows x {args.episodes} episodes in {wall:.0f} s wall, "
          f"{args.workers} worker(s)")  # fmt: skip
    if args.fast_json:
        Path(args.fast_json).write_text(
            json.dumps({"episodes": args.episodes, "wall_s": wall, "rows": [r.to_dict() for r in rows]},
                       indent=1), encoding="utf-8")  # fmt: skip
    if args.doc:
        from bench.reliability_doc import write_block

        write_block("fast", fast_table(rows), Path(args.doc))


def _sitl_main(cells: Sequence[Cell], schemes: Sequence[str], args: argparse.Namespace) -> None:
    rows: list[SitlOutcome] = []
    for cell, scheme in itertools.product(cells, schemes):
        out = asyncio.run(fly_cell(cell, scheme, speedup=args.speedup))
        rows.append(out)
        print(f"{cell.name:9s} {scheme:12s} collisions {out.collisions}  "
              f"min sep {out.min_separation_m:.2f} m  guard {out.guard_interventions}  "
              f"arrived {out.arrived}/{out.vehicles}  ({out.wall_s:.0f} s)", flush=True)  # fmt: skip
    print()
    print(sitl_table(rows), end="")
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for r in rows], indent=1), encoding="utf-8")
    if args.doc:
        from bench.reliability_doc import write_block

        write_block("sitl", sitl_table(rows), Path(args.doc))


if __name__ == "__main__":
    raise SystemExit(main())
