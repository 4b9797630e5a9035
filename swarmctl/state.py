"""Immutable snapshots of the swarm, as the controller sees it at one moment.

The controller builds these once per display/telemetry period; the terminal
view, the MQTT bridge and the flight summary consume them. Plain data: no
references to live link objects, so a snapshot can cross a queue or a thread.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["SwarmSnapshot", "VehicleSnapshot"]


@dataclass(frozen=True, slots=True)  # no __dict__: 250 fewer tracked objects per snapshot
class VehicleSnapshot:
    vehicle_id: str
    system_id: int
    phase: str                                  # e.g. "connect", "arm", "takeoff", "flock", "land", "done"
    mode: str                                   # autopilot mode name, e.g. "OFFBOARD", "GUIDED"
    armed: bool
    position_ned_m: tuple[float, float, float]  # shared swarm frame, about the mission origin
    velocity_ned_m_s: tuple[float, float, float]
    neighbour_count: int = 0
    link_quality: float = 1.0                   # 0..1, share of expected packets received
    heartbeat_age_s: float = 0.0
    stale: bool = False                         # telemetry older than the failsafe threshold
    lost: bool = False                          # no heartbeat beyond the lost threshold
    crashed: bool = False
    arrived: bool = False
    # Age of the newest position measurement (controller clock now minus when it was measured,
    # through the vehicle's TIMESYNC offset) and the newest TIMESYNC round trip; None: unknown.
    telemetry_age_s: float | None = None
    rtt_s: float | None = None
    guard_interventions: int = 0  # control ticks in which the separation guard changed its command
    # Its packets and position samples the link's trust checks did not use (another address,
    # implausible: docs/mavlink.md "Link trust"), since the flight started.
    rejected: int = 0

    @property
    def speed_m_s(self) -> float:
        vn, ve, vd = self.velocity_ned_m_s
        return float((vn * vn + ve * ve + vd * vd) ** 0.5)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speed_m_s"] = self.speed_m_s
        return d


@dataclass(frozen=True, slots=True)
class SwarmSnapshot:
    time_s: float                 # controller clock
    elapsed_s: float              # since the flight started
    vehicles: tuple[VehicleSnapshot, ...] = field(default_factory=tuple)
    compactness_m: float = 0.0    # mean pairwise distance of the flying vehicles (paper eq. 13)
    waypoint_index: int = 0
    waypoint_count: int = 0
    phase: str = ""
    bad_packets: int = 0          # malformed, wrongly signed or unsigned (on a signed link) packets

    @property
    def rejected(self) -> int:
        """Packets and samples the trust checks did not use, over every vehicle."""
        return sum(v.rejected for v in self.vehicles)

    def to_dict(self) -> dict[str, Any]:
        return {
            "time_s": self.time_s,
            "elapsed_s": self.elapsed_s,
            "compactness_m": self.compactness_m,
            "waypoint_index": self.waypoint_index,
            "waypoint_count": self.waypoint_count,
            "phase": self.phase,
            "bad_packets": self.bad_packets,
            "rejected": self.rejected,
            "vehicles": [v.to_dict() for v in self.vehicles],
        }
