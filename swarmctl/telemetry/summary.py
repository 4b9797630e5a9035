"""The end-of-flight summary: per-vehicle outcomes and swarm figures, on screen and as JSON.

:class:`SummaryAccumulator` watches the stream of snapshots (cheap: the separation
is a nearest-neighbour query over the flying vehicles) and
:meth:`SummaryAccumulator.finish` builds a :class:`FlightSummary`: arrivals,
crashed and lost vehicles (flags are sticky: a vehicle lost once is reported
lost, with when), mean compactness, the minimum separation between flying
vehicles, the pairs that came closer than ``conflict_distance_m`` (the mission's
failsafe.min_separation_m), duration, waypoints reached, per vehicle the median
and maximum telemetry age and TIMESYNC round trip, the packets and samples the
link's trust checks rejected (and the link's bad packets) and, when given, the
control loop's tick timing. The controller may pass its own per-tick figures (it
sees every tick; the accumulator may see fewer).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from swarmctl.errors import UserError
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.atomic import write_atomic
from swarmctl.telemetry.jsonsafe import dumps

__all__ = ["FlightSummary", "SummaryAccumulator", "VehicleOutcome"]


@dataclass(frozen=True)
class VehicleOutcome:
    vehicle_id: str
    system_id: int
    arrived: bool
    crashed: bool
    lost: bool
    final_phase: str
    final_mode: str
    first_lost_s: float | None = None     # elapsed time when first reported lost
    first_crash_s: float | None = None
    note: str = ""                        # e.g. a phase failure reason from the controller
    # Age of the newest position measurement and TIMESYNC round trip over the snapshots
    # (None: never known, e.g. a vehicle that never sent a position or answered TIMESYNC)
    telemetry_age_median_s: float | None = None
    telemetry_age_max_s: float | None = None
    rtt_median_s: float | None = None
    rtt_max_s: float | None = None
    # its packets and position samples the link's trust checks did not use (docs/mavlink.md)
    rejected: int = 0

    @property
    def outcome(self) -> str:
        return ("crashed" if self.crashed else "lost" if self.lost
                else "arrived" if self.arrived else "did not arrive")


@dataclass(frozen=True)
class FlightSummary:
    mission: str
    started_utc: str
    duration_s: float
    vehicles: tuple[VehicleOutcome, ...]
    mean_compactness_m: float             # NaN when fewer than two vehicles ever flew
    min_separation_m: float               # inf when fewer than two vehicles ever flew
    waypoints_reached: int
    waypoint_count: int
    timing: Mapping[str, float] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    # pairs of flying vehicles seen closer than failsafe.min_separation_m: (a, b, closest m)
    conflicts: tuple[tuple[str, str, float], ...] = ()
    conflict_distance_m: float = 0.0
    # logs of this flight that could not be written (tlog, trace, a summary copy): one line
    # each naming the file and the error; they never change the flight's outcome
    log_errors: tuple[str, ...] = ()
    # packets dropped as malformed, unsigned or wrongly signed (on a signed link)
    bad_packets: int = 0

    @property
    def rejected(self) -> int:
        """Packets and samples of the vehicles that the link's trust checks did not use."""
        return sum(v.rejected for v in self.vehicles)

    @property
    def arrived(self) -> tuple[str, ...]:
        return tuple(v.vehicle_id for v in self.vehicles if v.arrived and not v.crashed)

    @property
    def crashed(self) -> tuple[str, ...]:
        return tuple(v.vehicle_id for v in self.vehicles if v.crashed)

    @property
    def lost(self) -> tuple[str, ...]:
        return tuple(v.vehicle_id for v in self.vehicles if v.lost)

    @property
    def success(self) -> bool:
        """Every vehicle arrived, none crashed or was lost."""
        return len(self.arrived) == len(self.vehicles) and not self.crashed and not self.lost

    def to_dict(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "started_utc": self.started_utc,
            "duration_s": self.duration_s,
            "success": self.success,
            "vehicle_count": len(self.vehicles),
            "arrived_count": len(self.arrived),
            "crashed_count": len(self.crashed),
            "lost_count": len(self.lost),
            "arrived": list(self.arrived),
            "crashed": list(self.crashed),
            "lost": list(self.lost),
            "mean_compactness_m": self.mean_compactness_m,
            "min_separation_m": self.min_separation_m,
            "waypoints_reached": self.waypoints_reached,
            "waypoint_count": self.waypoint_count,
            "timing": dict(self.timing),
            "notes": list(self.notes),
            "log_errors": list(self.log_errors),
            "bad_packets": self.bad_packets,
            "rejected": self.rejected,
            "conflict_distance_m": self.conflict_distance_m,
            "conflicts": [{"vehicles": [a, b], "closest_m": d} for a, b, d in self.conflicts],
            "vehicles": [
                {
                    "vehicle_id": v.vehicle_id,
                    "system_id": v.system_id,
                    "outcome": v.outcome,
                    "arrived": v.arrived,
                    "crashed": v.crashed,
                    "lost": v.lost,
                    "final_phase": v.final_phase,
                    "final_mode": v.final_mode,
                    "first_lost_s": v.first_lost_s,
                    "first_crash_s": v.first_crash_s,
                    "note": v.note,
                    "telemetry_age_median_s": v.telemetry_age_median_s,
                    "telemetry_age_max_s": v.telemetry_age_max_s,
                    "rtt_median_s": v.rtt_median_s,
                    "rtt_max_s": v.rtt_max_s,
                    "rejected": v.rejected,
                }
                for v in self.vehicles
            ],
        }

    def to_json(self) -> str:
        return dumps(self.to_dict(), indent=2) + "\n"

    def write_json(self, path: str | Path) -> Path:
        """Write atomically (see :mod:`swarmctl.telemetry.atomic`): an existing file is
        replaced whole or, on any error, left as it was."""
        p = Path(path)
        try:
            write_atomic(p, self.to_json().encode("utf-8"))
        except OSError as err:
            raise UserError(f"{p}: cannot write the summary: {err.strerror or err}") from None
        return p

    def text(self) -> str:
        n = len(self.vehicles)

        def named(ids: tuple[str, ...]) -> str:
            return f" ({', '.join(ids)})" if ids else ""

        sep = "-" if math.isinf(self.min_separation_m) else f"{self.min_separation_m:.2f} m"
        comp = "-" if math.isnan(self.mean_compactness_m) else f"{self.mean_compactness_m:.1f} m"
        lines = [
            f"flight {self.mission!r}: {n} vehicles, {self.duration_s:.1f} s"
            + ("" if self.success else "  (NOT all vehicles arrived)"),
            f"  arrived {len(self.arrived)}/{n}, crashed {len(self.crashed)}{named(self.crashed)}, "
            f"lost {len(self.lost)}{named(self.lost)}",
            f"  mean compactness {comp}, min separation {sep}",
            f"  waypoints {self.waypoints_reached}/{self.waypoint_count}",
        ]
        if self.conflicts:
            worst = sorted(self.conflicts, key=lambda c: c[2])[:3]
            lines.append(f"  separation conflicts: {len(self.conflicts)} pair(s) closer than "
                         f"{self.conflict_distance_m:g} m ("
                         + ", ".join(f"{a}/{b} {d:.2f} m" for a, b, d in worst)
                         + (", ..." if len(self.conflicts) > 3 else "") + ")")
        others = [v for v in self.vehicles if not v.arrived or v.crashed or v.lost or v.note]
        lines += [f"  {v.vehicle_id}: {v.outcome}, ended in {v.final_phase}"
                  + (f" ({v.note})" if v.note else "") for v in others]
        lines += _link_lines(self.vehicles)
        if self.bad_packets or self.rejected:
            most = sorted((v for v in self.vehicles if v.rejected), key=lambda v: -v.rejected)[:3]
            lines.append(f"  link trust: {self.bad_packets} bad packets, {self.rejected} rejected"
                         + (" (" + ", ".join(f"{v.vehicle_id} {v.rejected}" for v in most) + ")"
                            if most else ""))
        t = self.timing
        if t:
            def ms(key: str) -> str:
                value = t.get(key, float("nan"))
                return "-" if not math.isfinite(value) else f"{1000 * value:.2f} ms"

            lines.append(f"  control ticks: jitter p50 {ms('jitter_p50_s')}, p99 "
                         f"{ms('jitter_p99_s')}; compute p99 {ms('compute_p99_s')}")
        lines += [f"  note: {note}" for note in self.notes]
        lines += [f"  log error: {e}" for e in self.log_errors]
        return "\n".join(lines)


def _link_lines(vehicles: tuple[VehicleOutcome, ...]) -> list[str]:
    """Swarm-wide telemetry age and round trip: the median vehicle's median, the worst vehicle."""
    lines = []
    for label, median_of, max_of, unit in (
        ("telemetry age", "telemetry_age_median_s", "telemetry_age_max_s", "s"),
        ("TIMESYNC round trip", "rtt_median_s", "rtt_max_s", "ms"),
    ):
        known = [v for v in vehicles if getattr(v, median_of) is not None]
        if not known:
            continue
        scale, digits = (1000.0, 0) if unit == "ms" else (1.0, 2)
        median = float(np.median([getattr(v, median_of) for v in known]))
        worst = max(known, key=lambda v: getattr(v, max_of))
        lines.append(f"  {label}: median {scale * median:.{digits}f} {unit}, max "
                     f"{scale * getattr(worst, max_of):.{digits}f} {unit} ({worst.vehicle_id})")
    return lines


class _Spread:
    """Median and max of a long series in bounded memory: every ``stride``-th value is kept,
    the stride doubling whenever ``cap`` values are held (an even thinning in time). The
    values are kept as doubles (8 bytes each, not 32 as floats in a list): two per
    vehicle, 16 KiB each at most."""

    def __init__(self, cap: int = 1024) -> None:
        self.cap = cap
        self.kept: array[float] = array("d")
        self.stride = 1
        self.seen = 0
        self.max = -math.inf

    def add(self, value: float | None) -> None:
        if value is None or not math.isfinite(value):
            return
        self.max = max(self.max, value)
        if self.seen % self.stride == 0:
            self.kept.append(value)
            if len(self.kept) >= self.cap:
                self.kept = self.kept[::2]
                self.stride *= 2
        self.seen += 1

    def median(self) -> float | None:
        return float(np.median(self.kept)) if self.kept else None

    def maximum(self) -> float | None:
        return self.max if self.kept else None


class SummaryAccumulator:
    """Feed every snapshot (or every few) with ``observe``; ``finish`` builds the summary."""

    def __init__(self, mission: str, started: datetime | None = None, *,
                 conflict_distance_m: float = 0.0) -> None:
        self.mission = mission
        self.conflict_distance_m = conflict_distance_m  # failsafe.min_separation_m
        self._conflicts: dict[tuple[str, str], float] = {}
        self.started = (started or datetime.now(UTC)).astimezone(UTC)
        self.latest: SwarmSnapshot | None = None
        self._arrived: set[str] = set()
        self._crashed: dict[str, float] = {}
        self._lost: dict[str, float] = {}
        self._compactness_sum_m = 0.0
        self._compactness_count = 0
        self._min_separation_m = math.inf
        self._max_waypoint = 0
        self._age: dict[str, _Spread] = {}
        self._rtt: dict[str, _Spread] = {}

    def observe(self, snap: SwarmSnapshot) -> None:
        self.latest = snap
        for v in snap.vehicles:
            if v.arrived:
                self._arrived.add(v.vehicle_id)
            if v.crashed:
                self._crashed.setdefault(v.vehicle_id, snap.elapsed_s)
            if v.lost:
                self._lost.setdefault(v.vehicle_id, snap.elapsed_s)
            if v.telemetry_age_s is not None:
                self._age.setdefault(v.vehicle_id, _Spread()).add(v.telemetry_age_s)
            if v.rtt_s is not None:
                self._rtt.setdefault(v.vehicle_id, _Spread()).add(v.rtt_s)
        flying = [v for v in snap.vehicles if _flying(v)]
        if len(flying) >= 2:
            if math.isfinite(snap.compactness_m):
                self._compactness_sum_m += snap.compactness_m
                self._compactness_count += 1
            pos = np.array([v.position_ned_m for v in flying], dtype=np.float64)
            # nearest-neighbour distances by k-d tree: O(N log N), not O(N^2), at 250 vehicles
            tree = cKDTree(pos)
            nearest, _ = tree.query(pos, k=2)
            self._min_separation_m = min(self._min_separation_m, float(nearest[:, 1].min()))
            if self.conflict_distance_m > 0.0:
                for i, j in tree.query_pairs(self.conflict_distance_m):
                    a, b = sorted((flying[i].vehicle_id, flying[j].vehicle_id))
                    gap = float(np.linalg.norm(pos[i] - pos[j]))
                    self._conflicts[(a, b)] = min(gap, self._conflicts.get((a, b), math.inf))
        # waypoint_index k means waypoints 0..k-1 were reached; the controller leaves it on
        # the last one and marks vehicles arrived when the flock's centre reaches that
        reached = snap.waypoint_count if self._arrived else snap.waypoint_index
        self._max_waypoint = max(self._max_waypoint, reached)

    def finish(
        self,
        *,
        duration_s: float | None = None,
        mean_compactness_m: float | None = None,
        min_separation_m: float | None = None,
        waypoints_reached: int | None = None,
        timing: Mapping[str, float] | None = None,
        notes: tuple[str, ...] = (),
        vehicle_notes: Mapping[str, str] | None = None,
    ) -> FlightSummary:
        """Overrides (from the control loop, which sees every tick) win over what was observed."""
        last = self.latest
        vehicles = last.vehicles if last is not None else ()
        vnotes = vehicle_notes or {}
        none = _Spread()
        outcomes = tuple(
            VehicleOutcome(
                vehicle_id=v.vehicle_id,
                system_id=v.system_id,
                arrived=v.vehicle_id in self._arrived,
                crashed=v.vehicle_id in self._crashed,
                lost=v.vehicle_id in self._lost,
                final_phase=v.phase,
                final_mode=v.mode,
                first_lost_s=self._lost.get(v.vehicle_id),
                first_crash_s=self._crashed.get(v.vehicle_id),
                note=vnotes.get(v.vehicle_id, ""),
                telemetry_age_median_s=self._age.get(v.vehicle_id, none).median(),
                telemetry_age_max_s=self._age.get(v.vehicle_id, none).maximum(),
                rtt_median_s=self._rtt.get(v.vehicle_id, none).median(),
                rtt_max_s=self._rtt.get(v.vehicle_id, none).maximum(),
                rejected=v.rejected,
            )
            for v in vehicles
        )
        observed_mean = (self._compactness_sum_m / self._compactness_count
                         if self._compactness_count else math.nan)
        count = last.waypoint_count if last is not None else 0
        return FlightSummary(
            mission=self.mission,
            started_utc=self.started.strftime("%Y-%m-%dT%H:%M:%SZ"),
            duration_s=(duration_s if duration_s is not None
                        else last.elapsed_s if last is not None else 0.0),
            vehicles=outcomes,
            mean_compactness_m=(observed_mean if mean_compactness_m is None
                                else mean_compactness_m),
            min_separation_m=(self._min_separation_m if min_separation_m is None
                              else min_separation_m),
            waypoints_reached=(min(self._max_waypoint, count) if waypoints_reached is None
                               else waypoints_reached),
            waypoint_count=count,
            timing=dict(timing or {}),
            notes=notes,
            conflicts=tuple((a, b, d) for (a, b), d in sorted(self._conflicts.items())),
            conflict_distance_m=self.conflict_distance_m,
            bad_packets=last.bad_packets if last is not None else 0,
        )


def _flying(v: VehicleSnapshot) -> bool:
    """Armed, not crashed or lost: the vehicles whose separation matters."""
    return v.armed and not v.crashed and not v.lost
