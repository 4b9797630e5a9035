"""Benchmark of swarmctl.guard.guard: median time per tick, with the estimator step.

One tick is what the controller does between the law and the setpoints: predict each
vehicle's position from its last sample (constant velocity, ``positions + velocities *
age``), then guard the law's commands. Cases: a random 2-D flock of N = 10, 50, 250
vehicles (a 6 m lattice jittered by up to 1 m, flying one way at about 3 m/s, commands
near the velocities, 0.3 m + 2 % of the speed of position uncertainty) among up to 40
obstacle points at least 4 m from the lattice, default parameters (2 m separation,
0.15 s delay) with a GuardState; the same at N = 250 with a 1 s delay; a batch of 200
episodes x 10 vehicles. Prints a table (median, the share of vehicles whose command the
guard changed, the median speed limit), whether the 250-vehicle cases meet the target,
and optionally writes JSON (keep generated results out of the repository: write to /tmp).

    python -m bench.bench_guard [--repeat 9] [--json /tmp/guard.json]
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

from bench.bench_flocking import median_s
from swarmctl.estimator import CommandHistory, predict
from swarmctl.guard import GuardParams, GuardResult, GuardState, guard

SPACING_M = 6.0     # lattice spacing of the flock (nearest neighbours 4-8 m apart)
OBSTACLES = 40
TARGET_MS = 1.0     # the target at 250 vehicles


def flock(n: int, rng: np.random.Generator, batch: int | None = None) -> dict[str, np.ndarray]:
    """A flock on a jittered square lattice, flying one way at about 3 m/s, among obstacle points."""
    lead = (n,) if batch is None else (batch, n)
    side = math.ceil(math.sqrt(n))
    lattice = np.array([(i % side, i // side) for i in range(n)], float) * SPACING_M
    pos = lattice + rng.uniform(-1.0, 1.0, size=(*lead, 2))
    heading = np.array([math.cos(0.6), math.sin(0.6)])
    vel = 3.0 * heading + rng.normal(0.0, 0.5, size=(*lead, 2))
    cmd = vel + rng.normal(0.0, 0.5, size=vel.shape)
    obstacles = rng.uniform(-10.0, side * SPACING_M + 10.0, size=(OBSTACLES, 2))
    clear = np.linalg.norm(obstacles[:, None] - lattice[None], axis=-1).min(axis=1) > 4.0 + 1.5
    obstacles = obstacles[clear]
    age = rng.uniform(0.05, 0.3, size=lead)
    return {"pos": pos, "vel": vel, "cmd": cmd, "obstacles": obstacles, "age": age}


PERIOD_S = 0.05    # the controller's default 20 Hz
CYCLE = 20         # ticks the flock flies on before the bench starts it over (1 s at 20 Hz)


def history(case: dict[str, np.ndarray], seconds: float = 4.0) -> CommandHistory:
    """What the controller sent over the last ``seconds``: commands near the velocities."""
    n = case["vel"].shape[-2]
    h = CommandHistory(n, PERIOD_S, seconds)
    rng = np.random.default_rng(1)
    for k in range(h.size):
        c = np.zeros((n, 3))
        c[:, :2] = case["vel"] + rng.normal(0.0, 0.3, size=case["vel"].shape)
        h.record(k * PERIOD_S, c, np.ones(n, np.bool_))
    return h


def tick(case: dict[str, np.ndarray], params: GuardParams, state: GuardState | None,
         sent: CommandHistory | None = None) -> GuardResult:
    """The estimator (swarmctl.estimator.predict, bounded by the commands sent) and the guard."""
    age = case["age"]
    if sent is None or case["pos"].ndim != 2:
        predicted = case["pos"] + case["vel"] * age[..., None]
        speed = np.sqrt(np.einsum("...d,...d->...", case["vel"], case["vel"]))
        uncertainty = 0.3 + speed * 0.02 + 0.5 * params.max_decel_m_s2 * age * age
    else:
        # What the controller holds for each vehicle already (NED, per-vehicle delays and
        # clock errors): only the estimator and the guard are timed.
        if "pos_ned" not in case:
            case = ned_inputs(case, params)
        est = predict(case["pos_ned"], case["vel_ned"], age, case["delay_s"], clock_error_s=case["clock_s"],
                      position_error_m=0.3, max_accel_m_s2=params.max_decel_m_s2, history=sent,
                      now_s=float(sent.time_s[-1]), fastest_way_out_s=case["fastest_s"])  # fmt: skip
        predicted, uncertainty = est.now_ned_m[:, :2], est.uncertainty_m
    return guard(predicted, case["vel"], case["cmd"], params, uncertainty_m=uncertainty,
                 obstacles=case["obstacles"], state=state)


def ned_inputs(case: dict[str, np.ndarray], params: GuardParams) -> dict[str, np.ndarray]:
    """The case with the estimator's inputs as the controller keeps them (3-D NED, per vehicle)."""
    n = case["pos"].shape[0]
    return {**case, "pos_ned": np.column_stack([case["pos"], np.full(n, -10.0)]),
            "vel_ned": np.column_stack([case["vel"], np.zeros(n)]), "delay_s": np.full(n, params.delay_s),
            "clock_s": np.full(n, 0.02), "fastest_s": np.full(n, 0.01)}


class Flying:
    """A case whose flock flies on at its velocities between ticks, started over every CYCLE ticks.

    The guard's neighbour list (GuardState) is rebuilt when a vehicle has moved too far
    since it was built, so a flock that stood still would only ever time the reuse.
    """

    def __init__(self, case: dict[str, np.ndarray], params: GuardParams) -> None:
        self.case = ned_inputs(case, params) if case["pos"].ndim == 2 else dict(case)
        self.start = case["pos"].copy()
        self.k = 0

    def advance(self) -> dict[str, np.ndarray]:
        c = self.case
        c["pos"] = self.start + c["vel"] * (PERIOD_S * (self.k % CYCLE))
        if "pos_ned" in c:
            c["pos_ned"][:, :2] = c["pos"]
        self.k += 1
        return c


def per_tick_ms(fn: Callable[[], object], ticks: int) -> list[float]:
    """Each call timed on its own (the p50 of these is the median tick)."""
    out = []
    for _ in range(ticks):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--ticks", type=int, default=400, help="ticks timed one by one for the p50")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rows: list[dict[str, object]] = []
    cases: list[tuple[str, dict[str, np.ndarray], GuardParams]] = []
    for n in (10, 50, 250):
        cases.append((f"N={n}", flock(n, rng), GuardParams(min_separation_m=2.0)))
    cases.append(("N=250, delay 1 s", flock(250, rng), GuardParams(min_separation_m=2.0, delay_s=1.0)))
    cases.append(("batch 200 x N=10", flock(10, rng, batch=200), GuardParams(min_separation_m=2.0)))

    for name, case, params in cases:
        state = GuardState(period_s=PERIOD_S)  # as the controller: it knows the pipeline
        sent = history(case) if case["pos"].ndim == 2 else None
        fly = Flying(case, params)
        for _ in range(state._window(params.delay_s)):  # fill the pipeline first
            tick(fly.advance(), params, state, sent)
        step = functools.partial(lambda f, p, st, h: tick(f.advance(), p, st, h), fly, params, state, sent)
        sec = median_s(step, args.repeat)
        ticks = per_tick_ms(step, args.ticks)
        once = tick(case, params, None, sent)
        rows.append({"case": name, "ms": sec * 1e3, "p50_ms": statistics.median(ticks),
                     "p90_ms": float(np.percentile(ticks, 90)), "changed": float(once.intervened.mean()),
                     "limit_m_s": float(np.median(once.speed_limit_m_s))})

    print(f"{'case':<20} {'mean ms/tick':>13} {'p50 ms':>7} {'p90 ms':>7} {'changed':>8} "
          f"{'median limit m/s':>17}")
    for r in rows:
        print(f"{r['case']:<20} {r['ms']:>13.3f} {r['p50_ms']:>7.3f} {r['p90_ms']:>7.3f} "
              f"{r['changed']:>8.0%} {r['limit_m_s']:>17.2f}")
    for r in rows:
        if str(r["case"]).startswith("N=250"):
            ok = float(r["p50_ms"]) < TARGET_MS  # type: ignore[arg-type]
            print(f"target: p50 < {TARGET_MS:g} ms at {r['case']}: {'met' if ok else 'NOT met'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
