"""Per-vehicle state as the network last heard it, plus link statistics.

Raw telemetry only, in each message's own units converted to SI: positions in
the vehicle's own frames (GLOBAL_POSITION_INT geodetic, LOCAL_POSITION_NED about
its EKF origin). Conversion into the swarm's shared frame belongs to the
controller, which does it for all vehicles at once.

Times: ``GlobalPosition.time`` is when a sample arrived (controller clock);
``sample_time`` when it was measured, from the vehicle's ``time_boot_ms`` mapped
through the vehicle's :class:`~swarmctl.link.timesync.TimesyncEstimator`
(``VehicleState.timesync``). Ages (``position_age_s``) are counted from the
measurement, so latency counts.

Trust (:mod:`swarmctl.link.trust`, docs/mavlink.md "Link trust"): a vehicle is bound
to the address it was first heard from (``transport``, ``peer``); ``rejected`` counts
what was not used, by reason, and ``rejected_sources`` where it came from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmctl.link.timesync import BootTimeUnwrapper, TimesyncEstimator
from swarmctl.link.transport import Peer, Transport
from swarmctl.link.trust import PositionCheck

__all__ = ["MAX_REJECTED_SOURCES", "GlobalPosition", "LinkStats", "SensedRanges", "VehicleState"]

FloatArray = NDArray[np.float64]

MAX_REJECTED_SOURCES = 16  # addresses remembered per vehicle in VehicleState.rejected_sources

# LinkStats.recent_loss averages over about this many packets.
LOSS_WINDOW = 100
_KEEP = 1.0 - 1.0 / LOSS_WINDOW


@dataclass
class LinkStats:
    """Packets heard from one vehicle, packets missed (sequence gaps), and a smoothed rate."""

    received: int = 0
    lost: int = 0
    rate_hz: float = 0.0
    # The recent loss rate: an exponential average over about the last LOSS_WINDOW packets.
    recent_loss: float = 0.0
    _last_seq: dict[int, int] = field(default_factory=dict)  # component id -> seq
    _window_start: float = 0.0
    _window_count: int = 0

    def on_packet(self, component_id: int, seq: int, now: float) -> None:
        self.received += 1
        last = self._last_seq.get(component_id)
        if last is not None:
            gap = (seq - last - 1) % 256
            # A huge "gap" is almost always a reboot or a duplicate sender, not 200 losses.
            if gap < 128:
                self.lost += gap
                # gap misses then one arrival, each weighing 1 / LOSS_WINDOW
                self.recent_loss = 1.0 - (1.0 - self.recent_loss) * _KEEP**gap
        self.recent_loss *= _KEEP
        self._last_seq[component_id] = seq
        self._window_count += 1
        if now - self._window_start >= 1.0:
            elapsed = now - self._window_start
            inst = self._window_count / elapsed if self._window_start > 0.0 else 0.0
            self.rate_hz = inst if self.rate_hz == 0.0 else 0.5 * self.rate_hz + 0.5 * inst
            self._window_start = now
            self._window_count = 0

    @property
    def quality(self) -> float:
        """Fraction of packets received out of those sent (1.0 before anything is heard)."""
        total = self.received + self.lost
        return 1.0 if total == 0 else self.received / total


@dataclass
class GlobalPosition:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    velocity_ned_m_s: tuple[float, float, float]
    heading_deg: float | None  # None when the vehicle does not know it
    time: float  # controller clock when received
    time_boot_ms: int | None = None  # the vehicle's stamp as sent; None: it sent 0 (no stamp)
    vehicle_time_s: float | None = None  # that stamp unwrapped (2^32 ms wrap), vehicle boot clock
    # Controller clock when measured: vehicle_time_s mapped through the vehicle's clock
    # offset, never after ``time``; ``time`` itself when the vehicle does not stamp samples.
    sample_time: float = math.nan

    def __post_init__(self) -> None:
        if math.isnan(self.sample_time):
            self.sample_time = self.time

    @property
    def latency_s(self) -> float:
        """How old the sample was when it arrived (0 without a vehicle stamp)."""
        return self.time - self.sample_time


@dataclass
class SensedRanges:
    """One OBSTACLE_DISTANCE scan: bearings in NED (rad, from north toward east) and ranges (m)."""

    bearing_ned_rad: FloatArray
    distance_m: FloatArray
    time: float


@dataclass
class VehicleState:
    system_id: int
    component_id: int = 1
    autopilot: int | None = None  # MAV_AUTOPILOT of the heartbeat
    vehicle_type: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = 0  # MAV_LANDED_STATE; 0 = undefined
    last_heartbeat: float | None = None
    last_heard: float | None = None  # any packet from it (after its first heartbeat)
    first_heartbeat: float | None = None
    global_position: GlobalPosition | None = None
    local_position_ned_m: tuple[float, float, float] | None = None
    local_velocity_ned_m_s: tuple[float, float, float] | None = None
    local_time: float | None = None
    home: tuple[float, float, float] | None = None  # lat_deg, lon_deg, alt_amsl_m
    ekf_origin: tuple[float, float, float] | None = None  # from GPS_GLOBAL_ORIGIN
    yaw_rad: float | None = None
    sensors_health: int = 0
    gps_h_acc_m: float | None = None  # GPS_RAW_INT.h_acc (1 sigma); None: not reported
    sensors_present: int = 0
    sensed: SensedRanges | None = None
    status_texts: list[str] = field(default_factory=list)
    stats: LinkStats = field(default_factory=LinkStats)
    # Where the vehicle was heard, so replies reach it on shared or per-vehicle links.
    transport: Transport | None = None
    peer: Peer = None
    duplicate_sources: set[tuple[str, Peer]] = field(default_factory=set)
    autopilot_mismatch: bool = False
    # The vehicle's clock against the controller's (TIMESYNC, or the arrival fallback).
    timesync: TimesyncEstimator = field(default_factory=TimesyncEstimator)
    boot_time: BootTimeUnwrapper = field(default_factory=BootTimeUnwrapper)
    positions_dropped: int = 0  # GLOBAL_POSITION_INT not newer than the last one kept
    # Link trust: the baseline each position sample is judged against, what was rejected
    # (reason -> count, swarmctl.link.trust.REASONS) and from where (at most
    # MAX_REJECTED_SOURCES addresses, the rest as "other"), the newest signing timestamp
    # heard from its bound address, how often a signed packet moved it, the stream rates
    # it accepted (message id -> Hz).
    trust: PositionCheck = field(default_factory=PositionCheck)
    rejected: dict[str, int] = field(default_factory=dict)
    rejected_sources: dict[str, int] = field(default_factory=dict)
    newest_signature: int = 0
    moves: int = 0
    requested_rates_hz: dict[int, float] = field(default_factory=dict)

    @property
    def rejected_total(self) -> int:
        """Packets and samples of this vehicle that the trust checks did not use."""
        return sum(self.rejected.values())

    @property
    def rtt_s(self) -> float | None:
        """Round trip of the newest TIMESYNC exchange (s); None if the vehicle never answered."""
        return self.timesync.rtt_s

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED

    def silence_s(self, now: float) -> float:
        """Seconds since anything was heard from it (inf before its first heartbeat)."""
        last = self.last_heard if self.last_heard is not None else self.last_heartbeat
        return math.inf if last is None else now - last

    def heartbeat_age_s(self, now: float) -> float:
        return math.inf if self.last_heartbeat is None else now - self.last_heartbeat

    def position_age_s(self, now: float) -> float:
        """Age of the newest position sample: ``now`` minus when it was measured (inf: none yet)."""
        gp = self.global_position
        return math.inf if gp is None else now - gp.sample_time
