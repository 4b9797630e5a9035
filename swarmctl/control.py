"""The control loop: telemetry in the shared swarm frame -> flocking law -> velocity setpoints + events.

Owns, per tick at the mission rate (absolute deadlines, so no drift): the shared
frame (GLOBAL_POSITION_INT -> NED about the mission origin, so differing EKF
origins do not matter), the obstacle set (known shapes + OBSTACLE_DISTANCE
returns + every airborne vehicle outside the flock), the horizontal flocking
law, the vertical altitude hold, geofence clamping, waypoint progress and the
tick timing figures.

It is a detector: it never changes a vehicle's state. It reads each vehicle's
state (``FlockVehicle.fsm``, owned by the flight supervisor) to know whom to
stream to and who flocks, and reports what it sees as edge-triggered events
(telemetry stale / recovered, heartbeat lost / recovered, disarmed, fence and
separation breaches) through ``emit``; the supervisor decides what they mean.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmctl.estimator import CommandHistory, Estimate, predict
from swarmctl.flocking import FlockOutput, compute
from swarmctl.frames import GeoPoint, ned_from_geodetic
from swarmctl.gcpace import GcPacer
from swarmctl.guard import GuardParams, GuardState, guard, lost_run_s
from swarmctl.link.autopilots import AutopilotProfile
from swarmctl.link.clock import Clock
from swarmctl.link.network import Network
from swarmctl.link.vehicle import VehicleState
from swarmctl.mission import Mission, VehicleSpec
from swarmctl.obstacles import Polygon
from swarmctl.stats import TickSeries
from swarmctl.vehicle_fsm import AIRBORNE, MONITORED, TERMINAL, Event, EventKind, State, VehicleFsm

__all__ = [
    "ControlLoop",
    "FlockVehicle",
    "TickRecord",
    "TickTiming",
    "shared_positions",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

# Look this far ahead when clamping velocity at the geofence: past the stopping distance.
# A quadcopter at 3 m/s needs about 0.9 s of travel to stop (v^2 / 2a at ~2-3 m/s^2 plus
# ~0.15 s of telemetry and setpoint latency); with 1 s a vehicle pushed out by separation
# stopped a few cm past the fence in about one run in eight of the paper's scenario
# (tests/system/test_missions.py).
_FENCE_LOOKAHEAD_S = 1.5
# Sensed obstacle returns older than this are forgotten.
_SENSED_MAX_AGE_S = 1.0
# The loss rate the guard plans a run of lost setpoints for, at most (lost_run_s).
_MAX_LOSS = 0.9


@dataclass
class _Seen:
    """The detector's edge memory for one vehicle (what it last reported)."""

    stale: bool = False
    fresh_since: float | None = None  # controller time telemetry became fresh again
    lost: bool = False
    armed: bool = False
    fenced: bool = False
    close: bool = False


@dataclass
class FlockVehicle:
    """The controller's view of one mission vehicle; ``fsm`` is written by the supervisor only."""

    spec: VehicleSpec
    profile: AutopilotProfile
    state: VehicleState
    fsm: VehicleFsm = field(default_factory=VehicleFsm)
    phase: str = "connect"  # the phase (or stop command) last run, for results
    altitude_m: float = 10.0  # target, above the mission origin
    last_position_ned_m: FloatArray | None = None
    neighbour_count: int = 0
    arrived: bool = False
    lost: bool = False  # lost at some point of the flight
    rejoined: int = 0
    guard_interventions: int = 0  # ticks in which the separation guard changed its command
    setpoints_sent: int = 0
    seen: _Seen = field(default_factory=_Seen)

    @property
    def status(self) -> State:
        return self.fsm.state

    @property
    def streaming(self) -> bool:
        return self.fsm.streaming

    @property
    def reason(self) -> str:
        return self.fsm.reason


def shared_positions(
    states: Sequence[VehicleState], origin: GeoPoint
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """(N,3) NED positions about ``origin``, (N,3) NED velocities, (N,) bool have-fix."""
    n = len(states)
    lat = np.full(n, origin.lat_deg)
    lon = np.full(n, origin.lon_deg)
    alt = np.full(n, origin.alt_m)
    vel = np.zeros((n, 3))
    have = np.zeros(n, dtype=bool)
    for i, s in enumerate(states):
        gp = s.global_position
        if gp is not None:
            lat[i], lon[i], alt[i] = gp.lat_deg, gp.lon_deg, gp.alt_amsl_m
            vel[i] = gp.velocity_ned_m_s
            have[i] = True
    return ned_from_geodetic(lat, lon, alt, origin), vel, have


@dataclass
class TickTiming:
    """Per-tick timing: start lateness (jitter) and period in controller seconds, compute in wall seconds.

    Bounded memory (swarmctl.stats.TickSeries): the last ticks exactly, every tick in streaming figures.
    """

    jitter_s: TickSeries = field(default_factory=TickSeries)
    period_s: TickSeries = field(default_factory=TickSeries)
    compute_s: TickSeries = field(default_factory=TickSeries)
    overruns: int = 0

    def summary(self) -> dict[str, float]:
        return {
            "ticks": float(len(self.jitter_s)),
            "period_mean_s": self.period_s.mean(),
            "jitter_p50_s": self.jitter_s.quantile(0.50),
            "jitter_p99_s": self.jitter_s.quantile(0.99),
            "jitter_max_s": self.jitter_s.max,
            "compute_p50_s": self.compute_s.quantile(0.50),
            "compute_p99_s": self.compute_s.quantile(0.99),
            "overruns": float(self.overruns),
        }


@dataclass
class TickRecord:
    """What one tick saw and decided; the flight recorder's per-tick row."""

    time_s: float
    position_ned_m: FloatArray  # (N, 3) shared frame
    velocity_ned_m_s: FloatArray  # (N, 3)
    command_ned_m_s: FloatArray  # (N, 3)
    active: NDArray[np.bool_]  # (N,) flocking this tick
    output: FlockOutput | None
    target_ne_m: FloatArray | None
    waypoint_index: int


EventSink = Callable[[FlockVehicle, Event], None]

# The separation check counts each vehicle's reported GNSS error (1 sigma) this many times.
_CHECK_SIGMAS = 3.0
_PARKED_NE_M = 1.0e7  # where vehicles without a position are put for the guard (far from all)
# Bytes arriving this close to a tick's deadline (or after it) wait until the tick has run
# (swarmctl/link/backlog.py): decoding one datagram takes ~0.1 ms, hundreds may be ready.
_RECEIVE_MARGIN_S = 0.001


class ControlLoop:
    """Runs ticks at ``mission.control_rate_hz``; ``flocking`` switches hold -> flock."""

    def __init__(
        self,
        mission: Mission,
        network: Network,
        vehicles: Sequence[FlockVehicle],
        clock: Clock,
        *,
        emit: EventSink | None = None,
    ) -> None:
        self.mission = mission
        self.network = network
        self.vehicles = list(vehicles)
        self.clock = clock
        self.emit: EventSink = emit or (lambda _fv, _ev: None)
        self.period_s = 1.0 / mission.control_rate_hz
        self.ticks = 0
        self.last_tick_s: float | None = None  # controller time of the last completed tick
        self.guard_state = GuardState(period_s=self.period_s)  # every tick's commands are sent
        self.guard_interventions = 0
        fs = mission.failsafe
        # Long enough for the oldest sample the estimator uses (older ones are stale).
        self.sent_history = CommandHistory(len(self.vehicles), self.period_s,
                                           fs.stale_after_s + fs.response_s + 3.0)  # fmt: skip
        self._park_offsets = np.column_stack([np.arange(len(self.vehicles)) * 1.0e4,
                                              np.zeros(len(self.vehicles))])  # fmt: skip
        self.flocking = False
        self.waypoint_index = 0
        self.done = False
        self.timing = TickTiming()
        self.tick_hooks: list[Callable[[TickRecord], None]] = []
        self.last_record: TickRecord | None = None
        self.min_separation_m = math.inf
        self.compactness_sum_m = 0.0
        self.compactness_ticks = 0
        self.compactness_m = 0.0
        spacing = mission.flocking.obstacle_spacing_m
        pts = [s.boundary_points(spacing) for s in mission.obstacles]
        self.known_obstacles_ne_m: FloatArray = np.concatenate(pts, axis=0) if pts else np.zeros((0, 2))
        fence = mission.geofence
        self._fence = (
            Polygon(np.asarray(fence.polygon_ne_m, dtype=np.float64))
            if fence is not None and fence.polygon_ne_m
            else None
        )
        self._start: float | None = None
        self._next_deadline_s: float | None = None  # of the tick the loop waits for
        self.gc = GcPacer()
        self._after_tick: list[asyncio.Future[None]] = []

    # ------------------------------------------------------------ the loop

    async def after_next_tick(self, timeout_s: float = 0.5) -> None:
        """Return right after the next tick ends, or after ``timeout_s`` (wall) without one.

        For work in the loop's event loop that must not delay a tick (a telemetry snapshot
        of 250 vehicles takes milliseconds): done then, it comes out of the slack before
        the next tick, not out of that tick's start time.
        """
        waiter: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._after_tick.append(waiter)
        try:
            # asyncio.timeout, not wait_for: in Python 3.11 wait_for returns the result when
            # the tick ends in the same iteration as a cancellation, and the cancel is lost
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout_s):
                    await waiter
        finally:
            if waiter in self._after_tick:
                self._after_tick.remove(waiter)

    async def run(self, should_stop: Callable[[], bool]) -> None:
        """Tick until ``should_stop()``; deadlines are absolute so the rate never drifts."""
        start = self.clock.now()
        self._start = start
        k = 0
        previous: float | None = None
        backlog = self.network.backlog
        backlog.gate = self._tick_due  # what arrives while a tick is due waits until after it
        self.gc.start()  # collections after ticks, not at their deadlines (swarmctl/gcpace.py)
        try:
            while not should_stop():
                deadline = start + k * self.period_s
                self._next_deadline_s = deadline
                await self.clock.sleep_until(deadline)
                now = self.clock.now()
                late = now - deadline
                if late > self.period_s:
                    # Missed whole periods (a stalled loop): skip them rather than burst.
                    skipped = int(late // self.period_s)
                    self.timing.overruns += skipped
                    k += skipped
                self.timing.jitter_s.append(max(0.0, late))
                if previous is not None:
                    self.timing.period_s.append(now - previous)
                previous = now
                t0 = time.perf_counter()
                self.tick(now)
                self.timing.compute_s.append(time.perf_counter() - t0)  # wall (CPU) seconds
                self.ticks += 1
                self.last_tick_s = now
                k += 1
                self._next_deadline_s = start + k * self.period_s
                self.gc.collect()
                backlog.release()
                waiters, self._after_tick = self._after_tick, []
                for waiter in waiters:
                    if not waiter.done():
                        waiter.set_result(None)
        finally:
            self.gc.stop()
            self._next_deadline_s = None
            if backlog.gate == self._tick_due:
                backlog.gate = None
            backlog.release()

    def _tick_due(self) -> bool:
        """The receive gate (swarmctl/link/backlog.py): the next tick is due in under
        ``_RECEIVE_MARGIN_S`` or overdue, so bytes arriving now wait until after it."""
        deadline = self._next_deadline_s
        return deadline is not None and self.clock.now() >= deadline - _RECEIVE_MARGIN_S

    # ------------------------------------------------------------ one tick

    def tick(self, now: float) -> TickRecord:
        states = [fv.state for fv in self.vehicles]
        pos, vel, have = shared_positions(states, self.mission.origin)
        n = len(self.vehicles)
        for i, fv in enumerate(self.vehicles):
            if have[i]:
                fv.last_position_ned_m = pos[i]
            self._detect(fv, now, bool(have[i]))
        # Every airborne vehicle outside the flock is an obstacle to it, where last seen.
        outside = [
            fv.last_position_ned_m[:2]
            for fv in self.vehicles
            if fv.status in AIRBORNE and fv.status is not State.FLOCKING
            and fv.last_position_ned_m is not None and fv.state.armed
        ]  # fmt: skip
        active = np.array([fv.status is State.FLOCKING for fv in self.vehicles], dtype=bool)
        streaming = np.array([fv.streaming for fv in self.vehicles], dtype=bool)
        est = self.estimate(now, pos, vel, have)

        command = np.zeros((n, 3))
        out: FlockOutput | None = None
        target = self._target()
        if self.flocking and active.any():
            # The law sees every vehicle where it will be when this setpoint acts.
            obstacles = self._obstacles(est.effect_ned_m, active, now, outside)
            out = compute(
                est.effect_ned_m[:, :2], vel[:, :2], obstacles, target,
                self.mission.flocking.params, self.mission.flocking.scheme, active,
            )  # fmt: skip
            command[:, :2] = out.velocity
            for i, fv in enumerate(self.vehicles):
                fv.neighbour_count = int(out.neighbour_count[i])
        command[:, 2] = self._vertical(pos)
        self._fence_clamp(pos, command, active)
        if self.flocking and active.any() and self.mission.failsafe.guard:
            self._guard(est, vel, command, active, have)

        idx = np.flatnonzero(streaming)
        delivered = np.zeros(n, dtype=bool)
        if idx.size:
            sent = self.network.send_velocities_ned(
                [self.vehicles[i].state.system_id for i in idx], command[idx].tolist()
            )
            for i, ok in zip(idx.tolist(), sent, strict=True):
                if ok:
                    self.vehicles[i].setpoints_sent += 1
                    delivered[i] = True
        self.sent_history.record(now, command, delivered)

        if self.flocking and active.any():
            self._progress(pos, active)
            self._metrics(pos, active)
        self._separation(est.now_ned_m, self._reported_uncertainty(est, _CHECK_SIGMAS), active)
        record = TickRecord(now, pos, vel, command, active, out, target, self.waypoint_index)
        self.last_record = record
        for hook in self.tick_hooks:
            hook(record)
        return record

    # ------------------------------------------------------------ parts

    def _detect(self, fv: FlockVehicle, now: float, have: bool) -> None:
        """Edge-triggered events for one vehicle: each condition is reported once as it starts / ends."""
        state = fv.status
        if state is State.CONNECTING or state in TERMINAL:
            fv.seen = _Seen(armed=fv.state.armed)
            return
        fs = self.mission.failsafe
        seen = fv.seen
        s = fv.state
        hb_age = s.heartbeat_age_s(now)
        # Lost = nothing heard at all: a lossy link drops heartbeats (1 Hz) long before
        # it drops every one of the position messages (the control rate).
        lost = s.last_heartbeat is not None and s.silence_s(now) > fs.lost_after_s
        if lost and not seen.lost:
            seen.lost = True
            fv.lost = True
            self.emit(fv, Event(EventKind.HEARTBEAT_LOST, reason=f"nothing heard for {fs.lost_after_s:g} s"))
        elif not lost and seen.lost:
            seen.lost = False
            self.emit(fv, Event(EventKind.HEARTBEAT_RECOVERED, fs.stale_action, "heard again"))
        if hb_age < fs.stale_after_s:  # a fresh heartbeat: its arming state is current
            if seen.armed and not s.armed:
                why = "disarmed in flight (crash or autopilot failsafe)"
                self.emit(fv, Event(EventKind.DISARMED, reason=why))
            seen.armed = s.armed
        if fv.status in MONITORED:
            age = s.position_age_s(now)
            fresh = have and age <= fs.stale_after_s
            if not fresh and not seen.stale:
                seen.stale, seen.fresh_since = True, None
                self.emit(fv, Event(EventKind.TELEMETRY_STALE, fs.stale_action, f"telemetry {age:.1f} s old"))
            elif fresh and seen.stale:
                # Back only when fresh for as long as it took to call it stale: no flapping.
                if seen.fresh_since is None:
                    seen.fresh_since = now
                elif now - seen.fresh_since >= fs.stale_after_s and self.flocking:
                    seen.stale, seen.fresh_since = False, None
                    self.emit(fv, Event(EventKind.TELEMETRY_RECOVERED, reason="telemetry fresh again"))
            elif not fresh:
                seen.fresh_since = None
        else:
            seen.stale, seen.fresh_since = False, None

    def _reported_uncertainty(self, est: Estimate, sigmas: float) -> FloatArray:
        """The estimate's uncertainty with the GNSS error at least ``sigmas`` x what each vehicle reports.

        The estimate carries ``failsafe.position_error_m``; where a vehicle reports a larger
        error (GPS_RAW_INT.h_acc, 1 sigma) that counts instead: ``failsafe.gnss_sigmas``
        times for the guard, 3 times for the separation check (a conflict is only reported
        when certain).
        """
        fs = self.mission.failsafe
        return est.uncertainty_m + np.maximum(sigmas * est.gnss_sigma_m - fs.position_error_m, 0.0)

    def _separation(self, pos: FloatArray, uncertainty_m: FloatArray, active: NDArray[np.bool_]) -> None:
        """A conflict is reported only when certain: closer than the limit even at the far
        ends of both position errors (GNSS noise alone must never raise one)."""
        limit = self.mission.failsafe.min_separation_m
        idx = np.flatnonzero(active)
        close = np.zeros(len(self.vehicles), dtype=bool)
        if limit > 0.0 and idx.size >= 2:
            p = pos[idx]
            u = uncertainty_m[idx]
            reach = limit + 2.0 * float(u.max())
            from scipy.spatial import cKDTree

            pairs = cKDTree(p).query_pairs(reach, output_type="ndarray")
            if pairs.size:
                d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=-1)
                sure = d + u[pairs[:, 0]] + u[pairs[:, 1]] < limit
                close[idx[pairs[sure].ravel()]] = True
        for i, fv in enumerate(self.vehicles):
            if close[i] and not fv.seen.close:
                self.emit(fv, Event(EventKind.SEPARATION_BREACH,
                                    reason=f"closer than {limit:g} m to another vehicle"))  # fmt: skip
            fv.seen.close = bool(close[i])

    def _target(self) -> FloatArray | None:
        wps = self.mission.waypoints
        if not wps:
            return None
        wp = wps[min(self.waypoint_index, len(wps) - 1)]
        return np.array([wp.north_m, wp.east_m])

    def estimate(self, now: float, pos: FloatArray, vel: FloatArray, have: NDArray[np.bool_]) -> Estimate:
        """Constant-velocity prediction from each sample's age, bounded by the commands sent."""
        fs = self.mission.failsafe
        n = len(self.vehicles)
        age = np.zeros(n)
        down = np.full(n, self.period_s + fs.response_s)  # the setpoint's way to the vehicle
        clock_err = np.zeros(n)
        fastest = np.zeros(n)  # the fastest way out: half the smallest round trip
        sigma = np.zeros(n)  # the GNSS error each reports (GPS_RAW_INT.h_acc)
        for i, fv in enumerate(self.vehicles):
            s = fv.state
            if have[i]:
                age[i] = min(max(s.position_age_s(now), 0.0), fs.stale_after_s)
            # A setpoint's way out: half the slowest recent round trip, so jitter is covered.
            worst_rtt = s.timesync.worst_rtt_s
            if worst_rtt is not None:
                down[i] += 0.5 * worst_rtt
                fastest[i] = 0.5 * (s.timesync.best_rtt_s or 0.0)
            # None: no TIMESYNC answers, ages from arrival (they miss the link's minimum latency)
            err = s.timesync.uncertainty_s
            clock_err[i] = 0.0 if err is None else min(err, fs.stale_after_s)
            sigma[i] = s.gps_h_acc_m or 0.0
        return predict(pos, vel, age, down, clock_error_s=clock_err, position_error_m=fs.position_error_m,
                       max_accel_m_s2=fs.max_decel_m_s2, history=self.sent_history, now_s=now,
                       fastest_way_out_s=fastest, gnss_sigma_m=sigma)  # fmt: skip

    def _guard(
        self, est: Estimate, vel: FloatArray, command: FloatArray, active: NDArray[np.bool_],
        have: NDArray[np.bool_],
    ) -> None:
        """The separation guard on the horizontal commands (altitude layers are held apart vertically)."""
        fs = self.mission.failsafe
        # Every airborne vehicle takes part; those outside the flock as moving obstacles.
        # Vehicles on the ground (or unknown) are parked far away: the guard's memory is per index.
        flying = have & (active | np.array([fv.status in AIRBORNE and fv.state.armed
                                            for fv in self.vehicles], dtype=bool))  # fmt: skip
        pos2 = np.where(flying[:, None], est.now_ned_m[:, :2], _PARKED_NE_M + self._park_offsets)
        vel2 = np.where(flying[:, None], vel[:, :2], 0.0)
        part = active & have
        # A setpoint stays in force while those after it are lost: the run the loss heard
        # from each vehicle makes likely (the link assumed about as lossy each way).
        lost = np.array([lost_run_s(min(fv.state.stats.recent_loss, _MAX_LOSS), self.period_s)
                         for fv in self.vehicles])  # fmt: skip
        params = GuardParams(
            min_separation_m=fs.min_separation_m,
            max_decel_m_s2=fs.max_decel_m_s2,
            delay_s=float((est.delay_s + lost)[part].max()) if part.any() else self.period_s,
            max_speed_m_s=self.mission.flocking.params.max_speed,
        )
        unc = np.where(flying, self._reported_uncertainty(est, fs.gnss_sigmas), 0.0)
        res = guard(
            pos2, vel2, command[:, :2], params, uncertainty_m=unc,
            obstacles=self.known_obstacles_ne_m if self.known_obstacles_ne_m.size else None,
            active=part, state=self.guard_state,
        )  # fmt: skip
        changed = res.intervened & part
        command[part, :2] = res.velocity[part]
        for i in np.flatnonzero(changed):
            self.vehicles[i].guard_interventions += 1
        self.guard_interventions += int(changed.sum())

    def _obstacles(
        self, pos: FloatArray, active: NDArray[np.bool_], now: float, stale: list[FloatArray]
    ) -> FloatArray:
        parts = [self.known_obstacles_ne_m]
        if stale:
            parts.append(np.stack(stale))
        if self.mission.flocking.sensed_obstacles:
            for i, fv in enumerate(self.vehicles):
                s = fv.state.sensed
                if not active[i] or s is None or now - s.time > _SENSED_MAX_AGE_S:
                    continue
                if s.distance_m.size:
                    pts = pos[i, :2] + s.distance_m[:, None] * np.stack(
                        [np.cos(s.bearing_ned_rad), np.sin(s.bearing_ned_rad)], axis=-1
                    )
                    parts.append(pts)
        return np.concatenate(parts, axis=0)

    def _vertical(self, pos: FloatArray) -> FloatArray:
        """Down velocity holding each vehicle's altitude layer (ceiling and floor applied)."""
        spec = self.mission.flocking
        target_alt = np.array([fv.altitude_m for fv in self.vehicles])
        fence = self.mission.geofence
        if fence is not None and fence.ceiling_m is not None:
            target_alt = np.minimum(target_alt, fence.ceiling_m)
        if fence is not None and fence.floor_m is not None:
            target_alt = np.maximum(target_alt, fence.floor_m)
        climb = np.clip(spec.altitude_gain_1_s * (target_alt + pos[:, 2]), -spec.max_climb_m_s,
                        spec.max_climb_m_s)  # fmt: skip
        down: FloatArray = -climb
        return down

    def _fence_clamp(self, pos: FloatArray, command: FloatArray, active: NDArray[np.bool_]) -> None:
        fence = self.mission.geofence
        if fence is None:
            return
        for i, fv in enumerate(self.vehicles):
            if not active[i]:
                continue
            alt = -pos[i, 2]
            outside = self._fence is not None and float(self._fence.distance(pos[i, :2])) > 0.0
            above = fence.ceiling_m is not None and alt > fence.ceiling_m + 1.0
            if outside or above:
                command[i] = 0.0
                if not fv.seen.fenced:
                    fv.seen.fenced = True
                    reason = "outside the geofence" if outside else "above the fence ceiling"
                    self.emit(fv, Event(EventKind.FENCE_BREACH, fence.action, reason))
                continue
            fv.seen.fenced = False
            if self._fence is not None:
                ahead = pos[i, :2] + command[i, :2] * _FENCE_LOOKAHEAD_S
                if float(self._fence.distance(ahead)) > 0.0:
                    command[i, :2] = 0.0  # stop at the fence rather than cross it

    def _progress(self, pos: FloatArray, active: NDArray[np.bool_]) -> None:
        wps = self.mission.waypoints
        if self.done or not wps:
            return
        centre = pos[active, :2].mean(axis=0)
        wp = wps[self.waypoint_index]
        if math.hypot(centre[0] - wp.north_m, centre[1] - wp.east_m) <= wp.arrival_radius_m:
            log.info("flock centre reached waypoint %d (%s)", self.waypoint_index, wp.name)
            if self.waypoint_index + 1 < len(wps):
                self.waypoint_index += 1
            else:
                self.done = True
                for i, fv in enumerate(self.vehicles):
                    if active[i]:
                        fv.arrived = True

    def _metrics(self, pos: FloatArray, active: NDArray[np.bool_]) -> None:
        p = pos[active]
        if len(p) < 2:
            return
        from scipy.spatial.distance import pdist

        d = pdist(p)
        self.min_separation_m = min(self.min_separation_m, float(d.min()))
        self.compactness_m = float(d.mean())
        self.compactness_sum_m += self.compactness_m
        self.compactness_ticks += 1

    @property
    def mean_compactness_m(self) -> float:
        return self.compactness_sum_m / self.compactness_ticks if self.compactness_ticks else 0.0

    def elapsed_s(self) -> float:
        return 0.0 if self._start is None else self.clock.now() - self._start
