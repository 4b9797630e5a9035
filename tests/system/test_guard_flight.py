"""The separation guard in flight against the SITL, judged by the SITL's ground truth.

Real loopback UDP, the SITL's link faults on every vehicle in both directions, the
demo's geometry with 8 PX4 vehicles at 4x speed-up (bench/fault_matrix.py's cells).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from bench.fault_matrix import Cell, _faults, _min_airborne_distance, cell_mission
from sitl_sim.simulator import Simulator
from swarmctl.flight import Flight
from swarmctl.vehicle_fsm import EventKind
from tests.system.harness import fly_against_sitl

pytestmark = [pytest.mark.timeout(300)]

SPEEDUP = 4.0


async def _fly(
    cell: Cell, *, min_separation_m: float = 1.0, flock_timeout_s: float | None = None
) -> dict[str, Any]:
    mission = cell_mission(cell, "adaptive", SPEEDUP)
    mission = dataclasses.replace(
        mission, failsafe=dataclasses.replace(mission.failsafe, min_separation_m=min_separation_m))
    if flock_timeout_s is not None:
        flock = dataclasses.replace(mission.phases.flock, timeout_s=flock_timeout_s)
        mission = dataclasses.replace(mission, phases=dataclasses.replace(mission.phases, flock=flock))
    seen: dict[str, Any] = {"truth_m": math.inf, "measured_m": math.inf, "breaches": [], "h_acc_m": set()}

    async def watch(flight: Flight, sim: Simulator) -> None:
        emit = flight.loop.emit

        def record(fv: Any, ev: Any) -> None:
            if ev.kind is EventKind.SEPARATION_BREACH:
                seen["breaches"].append(fv.spec.id)
            emit(fv, ev)

        flight.loop.emit = record
        while True:
            seen["truth_m"] = min(seen["truth_m"], _min_airborne_distance(sim))
            rec = flight.loop.last_record
            if rec is not None and rec.active.sum() >= 2:
                p = rec.position_ned_m[rec.active]
                d = np.linalg.norm(p[:, None] - p[None], axis=-1)
                np.fill_diagonal(d, np.inf)
                seen["measured_m"] = min(seen["measured_m"], float(d.min()))
            if rec is not None and rec.active.any():  # flocking: GPS_RAW_INT has been heard by now
                seen["h_acc_m"] |= {fv.state.gps_h_acc_m for fv in flight.vehicles}
            await asyncio.sleep(0.05 / SPEEDUP)

    overrides = {"faults": _faults(cell), "seed": 1, "wind_ned_m_s": [cell.wind_m_s, 0.0, 0.0]}
    report, sim, _ = await fly_against_sitl(mission, timeout_s=280.0, during=watch, sitl_overrides=overrides)
    seen["report"], seen["crashes"] = report, len(sim.events)
    return seen


@pytest.mark.long  # a minute of wall time: scripts/long-tests.sh
async def test_500_ms_latency_with_200_ms_jitter_on_every_link_ends_with_no_collision() -> None:
    got = await _fly(Cell("lat500jit200", latency_ms=500, jitter_ms=200))
    report = got["report"]
    assert got["crashes"] == 0, report.to_dict()
    assert got["truth_m"] >= 1.0  # min_separation_m, from the SITL's truth
    # slower, not stuck: the guard slows the flock, which still gets there
    assert report.completed and all(v.arrived for v in report.vehicles), report.to_dict()
    assert sum(v.guard_interventions for v in report.vehicles) > 0


@pytest.mark.long  # half a minute: scripts/long-tests.sh (CI: tests/test_guard.py, the fast fault matrix)
async def test_correlated_gps_noise_of_1_5_m_raises_no_false_separation_conflict() -> None:
    # 90 s of flocking (the guard plans with 2 x 1.5 m each, so the flock is slow to spread)
    got = await _fly(Cell("gps1.5", gps_noise_m=1.5), min_separation_m=2.0, flock_timeout_s=90.0)
    assert got["h_acc_m"] == {1.5}  # the accuracy came from GPS_RAW_INT, for every vehicle
    assert got["crashes"] == 0 and got["truth_m"] >= 2.0
    assert not got["breaches"]  # ... so none reported
    # the noise did show: the controller's view of the closest pair is off from the truth
    assert got["measured_m"] != pytest.approx(got["truth_m"], abs=0.3)
