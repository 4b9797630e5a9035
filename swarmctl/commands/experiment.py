"""``swarmctl experiment FILE``: fast-time episodes of an experiment file, summarised.

Runs the chosen schemes (paired: identical starts and layouts) and optionally a
sweep of the conventional separation = avoidance weight, with a progress bar, then
prints a summary table; ``--json`` writes every episode and the exact spec.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from pathlib import Path

from swarmctl.errors import MissionError, UserError
from swarmctl.experiment.metrics import paired_difference
from swarmctl.experiment.results import ExperimentResult, load_results
from swarmctl.experiment.runner import Cell, run_experiment
from swarmctl.experiment.spec import (
    ExperimentSpec,
    apply_override,
    read_experiment_data,
    spec_from_dict,
    spec_to_dict,
)

__all__ = ["add_arguments", "parse_sweep", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", nargs="?", help="experiment YAML file (e.g. missions/paper-obstacles.yaml)")
    parser.add_argument(
        "--rerun", metavar="RESULTS.json", help="run again exactly the experiment stored in a results file"
    )
    parser.add_argument(
        "--scheme", choices=("adaptive", "conventional", "both"), default="both", help="default: both"
    )
    parser.add_argument("--episodes", type=int, help="episodes per scheme (default: the file's)")
    parser.add_argument("--seed", type=int, help="base seed (default: the file's)")
    parser.add_argument("--workers", type=int, help="worker processes (default: CPU count; 1 = no pool)")
    parser.add_argument("--chunk", type=int, help="episodes per batched task (default: automatic)")
    parser.add_argument(
        "--sweep",
        metavar="START:STOP:STEP",
        help="also run the conventional scheme at separation = avoidance weights START..STOP (Fig. 2)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a file setting, e.g. procedure.collision_distance=8 (repeatable)",
    )
    parser.add_argument("--json", metavar="PATH", help="write every episode, the summary and the spec")
    parser.add_argument(
        "--trace-episode",
        type=int,
        metavar="K",
        help="record episode K of every scheme as a Trace .npz beside the JSON (or in the cwd)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_sweep(text: str) -> list[float]:
    """'4.0:6.0:0.4' -> [4.0, 4.4, 4.8, 5.2, 5.6, 6.0] (inclusive of STOP within rounding)."""
    parts = text.split(":")
    try:
        start, stop, step = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"--sweep: expected START:STOP:STEP such as 4.0:6.0:0.4, got {text!r}") from None
    if not (step > 0 and stop >= start and math.isfinite(start + stop + step) and start >= 0):
        raise UserError(f"--sweep: need 0 <= START <= STOP and STEP > 0, got {text!r}")
    count = math.floor((stop - start) / step + 1e-9) + 1
    if count > 1000:
        raise UserError(f"--sweep: {count} weights is too many")
    return [round(start + i * step, 10) for i in range(count)]


def _spec(args: argparse.Namespace) -> ExperimentSpec:
    # --set applies to the file as written (so flocking.preset=paper changes the preset's
    # defaults), or to the complete stored spec of a results file.
    if args.rerun:
        data = spec_to_dict(load_results(args.rerun).spec)
        source = str(args.rerun)
    elif args.file:
        data = read_experiment_data(args.file)
        source = str(args.file)
    else:
        raise UserError("give an experiment FILE or --rerun RESULTS.json")
    if args.episodes is not None:
        data["episodes"] = args.episodes
    if args.seed is not None:
        data["seed"] = args.seed
    for assignment in args.overrides:
        apply_override(data, assignment)
    try:
        return spec_from_dict(data, source)
    except MissionError as err:
        if args.overrides:
            raise MissionError(err.field, f"{err.reason} (after --set)", source) from None
        raise


def _cells(args: argparse.Namespace) -> list[Cell]:
    schemes = ["adaptive", "conventional"] if args.scheme == "both" else [args.scheme]
    cells = [Cell(s) for s in schemes]  # type: ignore[arg-type]
    if args.sweep:
        cells += [Cell("conventional", w) for w in parse_sweep(args.sweep)]
    return cells


def _degradation(spec: ExperimentSpec) -> str:
    """One line saying what the controller sees and does differently, or ''."""
    parts: list[str] = []
    link = spec.link
    if link.enabled:
        way = "both ways" if link.commands else "telemetry only"
        parts.append(
            f"link {link.latency_ms:g} ms + U(0, {link.jitter_ms:g}) ms, loss {link.loss:g} ({way})"
        )
    if spec.sensing.enabled:
        parts.append(
            f"position noise {spec.sensing.gps_noise_m:g} {spec.units}, "
            f"correlation {spec.sensing.gps_correlation_s:g} s"
        )
    if spec.guard.enabled:
        g = spec.guard
        sep = g.min_separation_m if g.min_separation_m is not None else spec.procedure.collision_distance
        parts.append(f"guard {sep:g} {spec.units}")
    return "; ".join(parts)


def _print_summary(result: ExperimentResult) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    spec = result.spec
    exclude = spec.procedure.capped_episodes == "exclude"
    table = Table(
        title=f"{spec.name}: {spec.episodes} episodes, seed {spec.seed}, {spec.drones} drones"
        + (" (capped episodes excluded)" if exclude else ""),
        box=box.SIMPLE_HEAD,
        caption=f"compactness: mean ± 95% CI ({spec.units}); crashed: counted episodes; all: every episode; "
        f"drone: drone-drone crashes, every episode; min sep: closest two drones came ({spec.units})"
        + ("; guard: drone-updates it changed" if spec.guard.enabled else ""),
    )
    degraded = _degradation(spec)
    if degraded:
        table.title = f"{table.title}\n{degraded}"
    columns = ["cell", "compactness", "sd", "crashed", "all", "drone", "arrived", "capped", "min sep"]
    if spec.guard.enabled:
        columns.append("guard")
    for col in columns:
        table.add_column(col, justify="left" if col == "cell" else "right", no_wrap=True)
    for c in result.cells:
        s = c.summary
        lo, hi = s.compactness_ci95
        row = [
            c.label,
            f"{s.compactness_mean:.2f} ± {(hi - lo) / 2:.2f}",
            f"{s.compactness_sd:.2f}",
            str(s.crashed),
            str(s.crashed_all),
            str(s.crashed_drone_all),
            str(s.arrived),
            f"{s.capped}/{s.episodes}",
            f"{s.min_separation:.2f}" if math.isfinite(s.min_separation) else "-",
        ]
        if spec.guard.enabled:
            row.append(str(s.guard_interventions))
        table.add_row(*row)
    # Not a terminal (a pipe, a log): wide enough that the table never wraps.
    console = Console() if sys.stdout.isatty() else Console(width=140)
    console.print(table)
    try:
        a = result.cell("adaptive")
        c = result.cell("conventional")
    except KeyError:
        return
    pairs, diff, (lo, hi) = paired_difference(a.episodes, c.episodes, exclude)
    if pairs:
        console.print(
            f"paired difference adaptive - conventional compactness: {diff:+.2f} "
            f"[{lo:+.2f}, {hi:+.2f}] over {pairs} pairs ({spec.units})",
            highlight=False,
        )


def run(args: argparse.Namespace) -> int:
    spec = _spec(args)
    cells = _cells(args)
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: must be at least 1, got {args.workers}")
    if args.trace_episode is not None and not 0 <= args.trace_episode < spec.episodes:
        raise UserError(f"--trace-episode: must be in 0..{spec.episodes - 1}, got {args.trace_episode}")
    start = time.perf_counter()
    if args.quiet or not sys.stderr.isatty():
        result = run_experiment(
            spec, cells, workers=args.workers, chunk_size=args.chunk, trace_episode=args.trace_episode
        )
    else:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            transient=False,
        ) as bar:
            ids = {c: bar.add_task(c.label, total=spec.episodes) for c in cells}
            result = run_experiment(
                spec,
                cells,
                workers=args.workers,
                chunk_size=args.chunk,
                trace_episode=args.trace_episode,
                progress=lambda cell, k: bar.advance(ids[cell], k),
            )
    result.elapsed_s = time.perf_counter() - start
    result.command = "swarmctl experiment " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    _print_summary(result)
    print(f"{sum(c.summary.episodes for c in result.cells)} episodes in {result.elapsed_s:.1f} s")
    if args.json:
        path = result.save(args.json)
        print(f"wrote {path}")
    if result.traces:
        base = Path(args.json).with_suffix("") if args.json else Path(spec.name)
        for label, trace in result.traces.items():
            tpath = Path(f"{base}.{label.replace(' ', '_').replace('=', '')}.ep{args.trace_episode}.npz")
            trace.save(tpath)
            print(f"wrote {tpath}")
    return 0
