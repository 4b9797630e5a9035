"""What a flight returns: per-phase results, per-vehicle reports, the flight report and its exit status.

The exit status of ``swarmctl fly`` is decided here, from the report alone:

====  =====================================================================
code  meaning
====  =====================================================================
0     the flock reached the last waypoint; every vehicle arrived and ended
      its end action without failure, crash or loss
1     the flight ended early (operator, signal, flock timeout, too few
      vehicles ready) and no vehicle failed
3     one or more vehicles failed a phase, crashed, were lost, left the
      flock (stale, fence) or did not finish; the summary names them and why
4     an internal error: a flight task died; the stop action was applied
====  =====================================================================

(2 is a user error before the flight: a bad mission file; 130/143/129 a
second interrupt, SIGTERM or SIGHUP that ended the program without waiting.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "EXIT_EARLY",
    "EXIT_INTERNAL",
    "EXIT_OK",
    "EXIT_VEHICLES",
    "FlightReport",
    "PhaseResult",
    "VehicleReport",
]

EXIT_OK = 0
EXIT_EARLY = 1
EXIT_VEHICLES = 3
EXIT_INTERNAL = 4


@dataclass
class PhaseResult:
    phase: str
    ok: bool
    attempts: int
    detail: str = ""
    duration_s: float = 0.0


@dataclass
class VehicleReport:
    vehicle_id: str
    system_id: int
    phases: list[PhaseResult]
    status: str  # the final state of the vehicle's state machine (vehicle_fsm.State)
    arrived: bool
    lost: bool  # lost at some point of the flight (it may have come back)
    reason: str
    setpoints_sent: int
    failure: str = ""  # why this vehicle did not finish its mission ("" = it did)
    rejoined: int = 0  # times it came back into the flock after stale telemetry
    guard_interventions: int = 0  # control ticks in which the separation guard changed its command

    def to_dict(self) -> dict[str, Any]:
        return {
            "vehicle_id": self.vehicle_id,
            "system_id": self.system_id,
            "status": self.status,
            "arrived": self.arrived,
            "lost": self.lost,
            "reason": self.reason,
            "failure": self.failure,
            "rejoined": self.rejoined,
            "guard_interventions": self.guard_interventions,
            "setpoints_sent": self.setpoints_sent,
            "phases": [vars(p) for p in self.phases],
        }


@dataclass
class FlightReport:
    mission: str
    vehicles: list[VehicleReport]
    completed: bool  # the flock centre reached the last waypoint
    stop_reason: str
    duration_s: float
    flock_duration_s: float
    waypoints_reached: int
    mean_compactness_m: float
    min_separation_m: float
    timing: dict[str, float]
    problems: list[str] = field(default_factory=list)
    fatal: list[str] = field(default_factory=list)  # flight tasks that died, with their error

    @property
    def failed_vehicles(self) -> list[VehicleReport]:
        return [v for v in self.vehicles if v.failure]

    @property
    def exit_status(self) -> int:
        if self.fatal:
            return EXIT_INTERNAL
        if self.failed_vehicles:
            return EXIT_VEHICLES
        if not self.completed:
            return EXIT_EARLY
        return EXIT_OK

    def to_dict(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "completed": self.completed,
            "exit_status": self.exit_status,
            "stop_reason": self.stop_reason,
            "duration_s": self.duration_s,
            "flock_duration_s": self.flock_duration_s,
            "waypoints_reached": self.waypoints_reached,
            "arrived": sum(v.arrived for v in self.vehicles),
            "lost": [v.vehicle_id for v in self.vehicles if v.lost],
            "failed": {v.vehicle_id: v.failure for v in self.failed_vehicles},
            "fatal": self.fatal,
            "mean_compactness_m": self.mean_compactness_m,
            "min_separation_m": None if math.isinf(self.min_separation_m) else self.min_separation_m,
            "timing": self.timing,
            "problems": self.problems,
            "vehicles": [v.to_dict() for v in self.vehicles],
        }
