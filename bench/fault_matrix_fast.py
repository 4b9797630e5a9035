"""The fault matrix in fast time: every cell of ``bench.fault_matrix.CELLS`` through ``swarmctl experiment``.

Each cell's condition is put on an experiment scenario (default
``missions/fault-matrix.yaml``: metres-obstacles.yaml's 10 drones, the paper's
obstacles in metres, multicopter dynamics at 10 Hz, crash closer than 2 m, 300 s cap,
with starts at rest at least 4 m apart and drone-drone crashes counted from the first
frame, the SITL's wind rejection, and the guard in charge of every drone from the
first update, planning for GNSS errors up to 5 sigma) with the engine's link and
sensing model (docs/experiments.md, "Link, sensing and guard"):

- ``link.latency_ms``, ``link.jitter_ms``, ``link.loss`` on telemetry and on the
  commands (``link.commands: true``), independent per sample and direction;
- ``sensing.gps_noise_m`` with ``sensing.gps_correlation_s`` = 5 s (Gauss-Markov);
- ``dynamics.wind`` = [wind, 0]: a steady air-mass velocity along the field's x
  axis (the SITL cells blow north, its first axis);
- ``guard.enabled: true`` (the separation guard in the loop, min separation = the
  scenario's collision distance), and, as comparison columns, the same episodes
  with the guard off.

Both schemes fly the same episodes (paired: same starts, layouts and link draws).
Collisions, minimum separation and arrivals come from the engine's true positions.

    .venv/bin/python -m bench.fault_matrix --fast-only --episodes 100
    .venv/bin/python -m bench.fault_matrix_fast --cells baseline,lat1000 --episodes 20
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.fault_matrix import CELLS, GPS_CORRELATION_S, Cell
from swarmctl.experiment.metrics import EpisodeResult
from swarmctl.experiment.results import ExperimentResult
from swarmctl.experiment.runner import Cell as SchemeCell
from swarmctl.experiment.runner import run_experiment
from swarmctl.experiment.spec import ExperimentSpec, apply_override, read_experiment_data, spec_from_dict

__all__ = [
    "SCENARIO",
    "FastFigures",
    "FastRow",
    "fast_spec",
    "fast_table",
    "run_fast_cells",
]

SCENARIO = Path(__file__).resolve().parent.parent / "missions" / "fault-matrix.yaml"
SCHEMES = ("adaptive", "conventional")


@dataclass(frozen=True)
class FastFigures:
    """One scheme's figures over a cell's episodes (guard on or off)."""

    episodes: int
    drones: int  # per episode
    crashed_drone: int  # drones lost in drone-drone crashes, all episodes
    crashed_obstacle: int  # drones lost on obstacles, all episodes
    crashed_episodes: int  # episodes with at least one crash
    min_separation_m: float  # smallest true distance between two flying drones, any episode
    guard_interventions: int  # drone-updates whose command the guard changed, all episodes
    arrived: int  # drones that reached the target, all episodes
    capped: int  # episodes still flying at the frame cap
    duration_median_s: float  # episode duration: the last drone arrived or crashed, or the cap
    duration_max_s: float

    @property
    def crashed(self) -> int:
        return self.crashed_drone + self.crashed_obstacle


@dataclass(frozen=True)
class FastRow:
    """One cell x scheme: the guard-on figures and, if measured, the guard-off ones."""

    cell: str
    condition: str
    scheme: str
    min_separation_required_m: float  # the guard's min_separation_m
    guard_on: FastFigures
    guard_off: FastFigures | None
    wall_s: float  # of the cell's runs (both schemes, guard on and off)

    @property
    def safe(self) -> bool:
        """Issue 9's criterion with the guard on: 0 crashed drones, min separation >= the guard's."""
        g = self.guard_on
        return g.crashed == 0 and g.min_separation_m >= self.min_separation_required_m

    def to_dict(self) -> dict[str, Any]:
        def figs(f: FastFigures | None) -> dict[str, Any] | None:
            if f is None:
                return None
            d = dict(f.__dict__)
            d["min_separation_m"] = d["min_separation_m"] if math.isfinite(d["min_separation_m"]) else None
            return d

        return {
            "cell": self.cell,
            "condition": self.condition,
            "scheme": self.scheme,
            "min_separation_required_m": self.min_separation_required_m,
            "safe": self.safe,
            "guard_on": figs(self.guard_on),
            "guard_off": figs(self.guard_off),
            "wall_s": self.wall_s,
        }


def cell_overrides(cell: Cell, guard: bool) -> list[str]:
    """The ``--set`` assignments that put ``cell`` on a scenario (as ``swarmctl experiment`` takes them)."""
    return [
        f"link.latency_ms={cell.latency_ms:g}",
        f"link.jitter_ms={cell.jitter_ms:g}",
        f"link.loss={cell.loss:g}",
        "link.commands=true",
        f"sensing.gps_noise_m={cell.gps_noise_m:g}",
        f"sensing.gps_correlation_s={GPS_CORRELATION_S:g}",
        f"dynamics.wind=[{cell.wind_m_s:g}, 0]",
        f"guard.enabled={'true' if guard else 'false'}",
    ]


def fast_spec(
    cell: Cell,
    *,
    guard: bool = True,
    episodes: int = 100,
    seed: int | None = None,
    scenario: str | Path = SCENARIO,
    overrides: Sequence[str] = (),
) -> ExperimentSpec:
    """The scenario with ``cell``'s link, sensing and wind, the guard on or off."""
    data = read_experiment_data(scenario)
    data["episodes"] = episodes
    if seed is not None:
        data["seed"] = seed
    for assignment in [*cell_overrides(cell, guard), *overrides]:
        apply_override(data, assignment)
    return spec_from_dict(data, str(scenario))


def _figures(spec: ExperimentSpec, episodes: Sequence[EpisodeResult]) -> FastFigures:
    frame_s = spec.procedure.updates_per_frame * spec.dynamics.dt
    durations = [r.frames * frame_s for r in episodes]
    seps = [r.min_separation for r in episodes]
    return FastFigures(
        episodes=len(episodes),
        drones=spec.drones,
        crashed_drone=sum(r.crashed_drone for r in episodes),
        crashed_obstacle=sum(r.crashed_obstacle for r in episodes),
        crashed_episodes=sum(r.crashed > 0 for r in episodes),
        min_separation_m=min(seps, default=math.inf),
        guard_interventions=sum(r.guard_interventions for r in episodes),
        arrived=sum(r.arrived for r in episodes),
        capped=sum(r.capped for r in episodes),
        duration_median_s=statistics.median(durations) if durations else math.nan,
        duration_max_s=max(durations, default=math.nan),
    )


def _run(
    spec: ExperimentSpec, schemes: Sequence[str], workers: int, pool: Executor | None
) -> ExperimentResult:
    cells = [SchemeCell(s) for s in schemes]  # type: ignore[arg-type]
    return run_experiment(spec, cells, workers=workers, executor=pool)


def run_fast_cells(
    cells: Sequence[Cell] = CELLS,
    schemes: Sequence[str] = SCHEMES,
    *,
    episodes: int = 100,
    workers: int = 2,
    seed: int | None = None,
    guard_off: bool = True,
    scenario: str | Path = SCENARIO,
    overrides: Sequence[str] = (),
    on_row: Callable[[FastRow], None] | None = None,
) -> list[FastRow]:
    """Run every cell x scheme for ``episodes`` episodes with the guard on (and off).

    ``workers`` processes share one pool for the whole matrix (1 = in this process).
    ``overrides``: further ``--set`` assignments for every cell. ``on_row(row)`` is
    called as each row is done (progress). Rows are in cell order, then scheme order.
    """
    bad = set(schemes) - set(SCHEMES)
    if bad:
        raise ValueError(f"unknown scheme(s) {sorted(bad)}")
    rows: list[FastRow] = []
    pool: Executor | None = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        for cell in cells:
            t0 = time.perf_counter()
            spec_on = fast_spec(cell, guard=True, episodes=episodes, seed=seed, scenario=scenario,
                                overrides=overrides)  # fmt: skip
            on = _run(spec_on, schemes, workers, pool)
            off: ExperimentResult | None = None
            spec_off = spec_on
            if guard_off:
                spec_off = fast_spec(cell, guard=False, episodes=episodes, seed=seed, scenario=scenario,
                                     overrides=overrides)  # fmt: skip
                off = _run(spec_off, schemes, workers, pool)
            wall = time.perf_counter() - t0
            g = spec_on.guard
            required = (
                g.min_separation_m if g.min_separation_m is not None else spec_on.procedure.collision_distance
            )
            for scheme in schemes:
                row = FastRow(
                    cell=cell.name,
                    condition=cell.describe(),
                    scheme=scheme,
                    min_separation_required_m=required,
                    guard_on=_figures(spec_on, on.cell(scheme).episodes),
                    guard_off=None if off is None else _figures(spec_off, off.cell(scheme).episodes),
                    wall_s=wall,
                )
                rows.append(row)
                if on_row is not None:
                    on_row(row)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    return rows


def _sep(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:.2f} m"


def _crashes(f: FastFigures) -> str:
    return f"{f.crashed_drone} / {f.crashed_obstacle}"


def _duration(f: FastFigures) -> str:
    return f"{f.duration_median_s:.0f} / {f.duration_max_s:.0f} s"


def fast_table(rows: Sequence[FastRow]) -> str:
    """Markdown table, one line per cell x scheme; failures of the guard-on criterion in bold."""
    with_off = any(r.guard_off is not None for r in rows)
    head = ["cell", "condition", "scheme", "crashed drone / obstacle", "min true separation",
            "guard interventions / episode", "arrived", "capped", "duration median / max"]  # fmt: skip
    if with_off:
        head += ["guard off: crashed drone / obstacle", "guard off: min separation", "guard off: arrived",
                 "guard off: duration median / max"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        g = r.guard_on
        crashes = _crashes(g) if g.crashed == 0 else f"**{_crashes(g)}**"
        sep = _sep(g.min_separation_m)
        if math.isfinite(g.min_separation_m) and g.min_separation_m < r.min_separation_required_m:
            sep = f"**{sep}**"
        cols = [r.cell, r.condition, r.scheme, crashes, sep,
                f"{g.guard_interventions / max(g.episodes, 1):.0f}",
                f"{g.arrived}/{g.episodes * g.drones}", f"{g.capped}/{g.episodes}", _duration(g)]  # fmt: skip
        if with_off:
            o = r.guard_off
            if o is None:
                cols += ["-"] * 4
            else:
                cols += [_crashes(o), _sep(o.min_separation_m), f"{o.arrived}/{o.episodes * o.drones}",
                         _duration(o)]  # fmt: skip
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines) + "\n"


def progress_line(row: FastRow) -> str:
    g = row.guard_on
    off = ""
    if row.guard_off is not None:
        o = row.guard_off
        off = f"  | off: crashed {_crashes(o)}, min sep {_sep(o.min_separation_m)}, arrived {o.arrived}"
    return (f"{row.cell:9s} {row.scheme:12s} crashed {_crashes(g)}  min sep {_sep(g.min_separation_m)}  "
            f"guard {g.guard_interventions}  arrived {g.arrived}/{g.episodes * g.drones}  "
            f"capped {g.capped}  duration {_duration(g)}{off}  ({row.wall_s:.0f} s)")  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Fast-time cells only (``python -m bench.fault_matrix --fast-only`` is the same)."""
    from bench.fault_matrix import main as matrix_main

    return matrix_main(["--fast-only", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    raise SystemExit(main())
