"""Flight phases and the flight as a whole: connect, preflight, arm, take off, stream, mode, flock, end.

Each phase is confirmed by telemetry (not by the COMMAND_ACK alone) within the
mission's timeout, retried as many times as the mission allows, and recorded as
a :class:`PhaseResult` per vehicle; one vehicle failing never stops the others
unless ``failsafe.abort_on_vehicle_failure`` says so. The control loop
(:mod:`swarmctl.control`) runs throughout so setpoints stream before OFFBOARD.
An operator (Ctrl-C, MQTT) can ``request_stop`` at any time: every vehicle that
is airborne gets the end action (land, hold or return).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from swarmctl.control import ControlLoop, FlockVehicle
from swarmctl.errors import LinkError
from swarmctl.link.autopilots import AutopilotProfile, GenericMode, profile_for
from swarmctl.link.clock import Clock
from swarmctl.link.codec import mavlink
from swarmctl.link.network import Network
from swarmctl.link.url import UrlError, parse_url
from swarmctl.mission import Mission, PhaseLimit
from swarmctl.state import SwarmSnapshot, VehicleSnapshot

__all__ = ["Flight", "FlightReport", "PhaseResult", "VehicleReport"]

log = logging.getLogger(__name__)

# Messages the controller needs, and at what rate (Hz); GLOBAL_POSITION_INT follows the control rate.
# LOCAL_POSITION_NED only relates each EKF origin to the shared frame: a low rate does.
# ATTITUDE is stopped: GLOBAL_POSITION_INT.hdg places body-frame OBSTACLE_DISTANCE scans, and at
# 250 vehicles every stream costs ~10 us per message in pymavlink's decoder.
_STREAMS_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.0,  # 0 = stop the stream (autopilots send it by default)
}
# Sensors that must be healthy when present: gyro, accel, GPS.
_REQUIRED_SENSORS = 0x1 | 0x2 | 0x20
_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
_HOME_REQUEST_PERIOD_S = 2.0  # as MAVSDK does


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
    status: str
    arrived: bool
    lost: bool
    reason: str
    setpoints_sent: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "vehicle_id": self.vehicle_id,
            "system_id": self.system_id,
            "status": self.status,
            "arrived": self.arrived,
            "lost": self.lost,
            "reason": self.reason,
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

    def to_dict(self) -> dict[str, Any]:
        return {
            "mission": self.mission,
            "completed": self.completed,
            "stop_reason": self.stop_reason,
            "duration_s": self.duration_s,
            "flock_duration_s": self.flock_duration_s,
            "waypoints_reached": self.waypoints_reached,
            "arrived": sum(v.arrived for v in self.vehicles),
            "lost": [v.vehicle_id for v in self.vehicles if v.lost],
            "failed": [v.vehicle_id for v in self.vehicles if v.status in ("failed", "stale", "fenced")],
            "mean_compactness_m": self.mean_compactness_m,
            "min_separation_m": None if math.isinf(self.min_separation_m) else self.min_separation_m,
            "timing": self.timing,
            "problems": self.problems,
            "vehicles": [v.to_dict() for v in self.vehicles],
        }


class _PhaseError(Exception):
    def __init__(self, result: PhaseResult) -> None:
        self.result = result
        super().__init__(f"{result.phase}: {result.detail}")


class Flight:
    """One flight of a mission over an open :class:`Network`. ``await flight.run()``."""

    def __init__(self, mission: Mission, network: Network, clock: Clock | None = None) -> None:
        self.mission = mission
        self.network = network
        self.clock = clock or network.clock
        self.vehicles: list[FlockVehicle] = []
        self.results: dict[str, list[PhaseResult]] = {}
        for spec in mission.vehicles:
            profile = profile_for(spec.autopilot)
            state = network.expect(spec.system_id, profile.mav_autopilot)
            self.vehicles.append(FlockVehicle(spec, profile, state, altitude_m=spec.altitude_m))
            self.results[spec.id] = []
        self.loop = ControlLoop(mission, network, self.vehicles, self.clock, on_failsafe=self._on_failsafe)
        self._stop = asyncio.Event()
        self._stop_action: str | None = None
        self.stop_reason = ""
        self._background: set[asyncio.Task[Any]] = set()
        self._t0 = 0.0
        self._flock_t0: float | None = None
        self._flock_t1: float | None = None

    # ------------------------------------------------------------ operator

    def request_stop(self, action: str | None = None, reason: str = "operator") -> None:
        """End the flight now: every airborne vehicle gets ``action`` (default: the mission's end)."""
        if action is not None and action not in ("land", "hold", "rtl"):
            raise ValueError(f"unknown stop action {action!r}; expected land, hold or rtl")
        self._stop_action = action
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    def command_vehicle(self, vehicle_id: str, action: str) -> None:
        """An operator command for one vehicle: it leaves the flock and lands / holds / returns."""
        fv = next((f for f in self.vehicles if f.spec.id == vehicle_id), None)
        if fv is None:
            raise ValueError(f"no vehicle {vehicle_id!r} in this mission")
        mode: GenericMode = {"land": "land", "hold": "hold", "rtl": "return"}[action]  # type: ignore[assignment]
        if fv.status in ("flocking", "streaming"):
            fv.status = "done"
            fv.reason = f"operator command {action}"
        self._spawn(self._best_effort_mode(fv, mode))

    # ------------------------------------------------------------ the flight

    async def run(self) -> FlightReport:
        self._t0 = self.clock.now()
        await self._open_links()
        loop_task = asyncio.create_task(self.loop.run(lambda: False), name="control-loop")
        try:
            await self._prepare_all()
            flying = [fv for fv in self.vehicles if fv.status == "flocking"]
            failed = [fv for fv in self.vehicles if fv.status == "failed"]
            if self._stop.is_set():
                pass
            elif failed and self.mission.failsafe.abort_on_vehicle_failure:
                self.stop_reason = f"{failed[0].spec.id} failed {failed[0].phase}; mission aborts"
            elif len(flying) < self.mission.failsafe.min_vehicles:
                self.stop_reason = (
                    f"only {len(flying)} vehicle(s) ready, mission needs {self.mission.failsafe.min_vehicles}"
                )
            else:
                await self._flock()
            await self._end_all()
        finally:
            loop_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await loop_task
            for t in list(self._background):
                t.cancel()
        return self._report()

    async def _open_links(self) -> None:
        for url, specs in self.mission.links().items():
            try:
                await self.network.open(parse_url(url))
            except (LinkError, UrlError) as err:
                for spec in specs:
                    fv = self._by_id(spec.id)
                    fv.status, fv.reason = "failed", str(err)
                    self.results[spec.id].append(PhaseResult("connect", False, 1, str(err)))

    def _by_id(self, vehicle_id: str) -> FlockVehicle:
        return next(fv for fv in self.vehicles if fv.spec.id == vehicle_id)

    async def _prepare_all(self) -> None:
        tasks = [
            asyncio.create_task(self._prepare(fv), name=f"prepare-{fv.spec.id}")
            for fv in self.vehicles
            if fv.status == "waiting"
        ]
        if not tasks:
            return
        stop_wait: asyncio.Future[Any] = asyncio.create_task(self._stop.wait())
        gathered: asyncio.Future[Any] = asyncio.gather(*tasks, return_exceptions=True)
        abort = self.mission.failsafe.abort_on_vehicle_failure
        gathered.add_done_callback(self._log_prepare_errors)
        while not gathered.done():
            await asyncio.wait([gathered, stop_wait], return_when=asyncio.FIRST_COMPLETED)
            if stop_wait.done() or (abort and any(fv.status == "failed" for fv in self.vehicles)):
                for t in tasks:
                    t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await gathered
                break
        stop_wait.cancel()

    def _log_prepare_errors(self, gathered: asyncio.Future[Any]) -> None:
        if gathered.cancelled():
            return
        for r in gathered.result():
            if isinstance(r, Exception):
                log.error("preparing a vehicle failed", exc_info=r)
                self.network.report(f"preparing a vehicle failed: {r!r}")

    async def _prepare(self, fv: FlockVehicle) -> None:
        """Connect, preflight, (GUIDED,) arm, take off, stream, (OFFBOARD): ends 'flocking'."""
        try:
            await self._phase(fv, "connect", self._connect)
            await self._phase(fv, "preflight", self._preflight)
            if fv.profile.flock_mode_before_arm:
                await self._phase(fv, "mode", lambda f, lim: self._set_mode(f, "flock", lim))
            await self._phase(fv, "arm", self._arm)
            await self._phase(fv, "takeoff", self._takeoff)
            fv.status = "streaming"
            # A margin over the autopilot's minimum: the stream starts at the next tick.
            await self.clock.sleep(fv.profile.prestream_s * 1.2 + 2 * self.loop.period_s)
            if not fv.profile.flock_mode_before_arm:
                await self._phase(fv, "mode", lambda f, lim: self._set_mode(f, "flock", lim))
            fv.status = "flocking"
            fv.phase = "flock"
        except _PhaseError as err:
            fv.status = "failed"
            fv.reason = str(err)
            self.network.report(f"{fv.spec.id}: {err}")
            if fv.state.armed:
                # Airborne (or about to be) and not joining the flock: put it down.
                self._spawn(self._best_effort_mode(fv, "land"))

    async def _phase(
        self,
        fv: FlockVehicle,
        name: str,
        body: Callable[[FlockVehicle, PhaseLimit], Awaitable[tuple[int, str]]],
        limit_of: str | None = None,
    ) -> None:
        fv.phase = name
        limit = self.mission.phases.get(limit_of or name)
        t0 = self.clock.now()
        try:
            attempts, detail = await body(fv, limit)
        except _PhaseError as err:
            err.result.phase = name
            err.result.duration_s = self.clock.now() - t0
            self.results[fv.spec.id].append(err.result)
            raise
        self.results[fv.spec.id].append(PhaseResult(name, True, attempts, detail, self.clock.now() - t0))

    # ------------------------------------------------------------ phases

    async def _connect(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        s = fv.state
        if not await self.network.wait_for(lambda: s.last_heartbeat is not None, limit.timeout_s):
            raise _PhaseError(PhaseResult("connect", False, 1, f"no heartbeat within {limit.timeout_s:g} s"))
        if s.autopilot_mismatch:
            raise _PhaseError(
                PhaseResult(
                    "connect", False, 1,
                    f"heartbeat autopilot {s.autopilot} is not {fv.profile.name} "
                    f"({fv.profile.mav_autopilot})",
                )
            )  # fmt: skip
        if s.duplicate_sources:
            raise _PhaseError(PhaseResult("connect", False, 1, "system id claimed by two sources"))
        return 1, fv.profile.mode_name(s.custom_mode)

    async def _preflight(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        sid = fv.state.system_id
        rates = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.mission.control_rate_hz}
        rates.update(_STREAMS_HZ)
        if self.mission.flocking.sensed_obstacles:
            rates[mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE] = 5.0
        results = await self.network.request_message_intervals(sid, rates, timeout_s=0.5)
        refused = [r for r in results if not r.accepted]
        s = fv.state
        deadline = self.clock.now() + limit.timeout_s
        next_home = self.clock.now()
        while True:
            now = self.clock.now()
            if s.home is None and now >= next_home:
                self._spawn(self.network.request_message(sid, mavlink.MAVLINK_MSG_ID_HOME_POSITION))
                next_home = now + _HOME_REQUEST_PERIOD_S
            unhealthy = s.sensors_present & _REQUIRED_SENSORS & ~s.sensors_health
            if s.global_position is not None and s.home is not None and not unhealthy:
                break
            if now >= deadline:
                missing = [
                    name
                    for name, bad in (
                        ("position", s.global_position is None),
                        ("home", s.home is None),
                        (f"healthy sensors (bits {unhealthy:#x})", bool(unhealthy)),
                    )
                    if bad
                ]
                raise _PhaseError(
                    PhaseResult(
                        "preflight", False, 1,
                        f"no {', '.join(missing)} within {limit.timeout_s:g} s",
                    )
                )  # fmt: skip
            await self.clock.sleep(0.05)
        detail = f"{len(refused)} stream request(s) refused" if refused else ""
        return 1, detail

    async def _confirmed(
        self,
        fv: FlockVehicle,
        phase: str,
        command: int,
        params: tuple[float, ...],
        confirm: Callable[[], bool],
        limit: PhaseLimit,
        *,
        confirm_timeout_s: float | None = None,
    ) -> tuple[int, str]:
        """Send a command until telemetry confirms it, up to ``limit.retries`` more times."""
        sid = fv.state.system_id
        details: list[str] = []
        wait_s = limit.timeout_s if confirm_timeout_s is None else confirm_timeout_s
        for attempt in range(1, limit.retries + 2):
            if confirm():
                return attempt, "; ".join(details)
            res = await self.network.command_long(sid, command, params, timeout_s=1.0, retries=2)
            if res.accepted or res.result == mavlink.MAV_RESULT_IN_PROGRESS:
                if await self.network.wait_for(confirm, wait_s):
                    return attempt, "; ".join(details)
                details.append(f"attempt {attempt}: accepted but not confirmed in {wait_s:g} s")
            else:
                details.append(f"attempt {attempt}: {res.describe()}")
                # Denied or temporarily rejected (many vehicles switching at once): back off.
                await self.clock.sleep(0.2 * attempt)
        raise _PhaseError(PhaseResult(phase, False, limit.retries + 1, "; ".join(details)))

    async def _set_mode(self, fv: FlockVehicle, mode: GenericMode, limit: PhaseLimit) -> tuple[int, str]:
        p: AutopilotProfile = fv.profile
        s = fv.state
        return await self._confirmed(
            fv,
            "mode",
            mavlink.MAV_CMD_DO_SET_MODE,
            p.set_mode_params(mode, s.armed),
            lambda: p.is_mode(s.custom_mode, mode),
            limit,
        )

    async def _arm(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        s = fv.state
        return await self._confirmed(
            fv, "arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), lambda: s.armed, limit
        )

    async def _takeoff(self, fv: FlockVehicle, limit: PhaseLimit) -> tuple[int, str]:
        s = fv.state
        assert s.home is not None
        home_amsl = s.home[2]
        target_amsl = self.mission.origin.alt_m + fv.altitude_m
        rel = target_amsl - home_amsl
        tolerance = max(0.5, 0.1 * rel)
        param7 = fv.profile.takeoff_param7(rel, home_amsl)
        nan = math.nan

        def reached() -> bool:
            gp = s.global_position
            return gp is not None and gp.alt_amsl_m >= target_amsl - tolerance

        return await self._confirmed(
            fv, "takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, param7),
            reached, limit,
        )  # fmt: skip

    # ------------------------------------------------------------ flocking and the end

    async def _flock(self) -> None:
        self.loop.flocking = True
        self._flock_t0 = self.clock.now()
        log.info(
            "flocking with %d vehicle(s)", sum(fv.status == "flocking" for fv in self.vehicles)
        )
        timeout_s = self.mission.phases.flock.timeout_s
        while not self._stop.is_set():
            if self.loop.done:
                self.stop_reason = "flock reached the last waypoint"
                break
            flying = sum(fv.status == "flocking" for fv in self.vehicles)
            if flying < self.mission.failsafe.min_vehicles:
                self.stop_reason = f"only {flying} vehicle(s) still flocking"
                break
            if self.clock.now() - self._flock_t0 > timeout_s:
                self.stop_reason = f"flock phase timed out after {timeout_s:g} s"
                break
            await self.clock.sleep(self.loop.period_s)
        self._flock_t1 = self.clock.now()
        self.loop.flocking = False  # everyone still streaming now holds position

    async def _end_all(self) -> None:
        action = self._stop_action or self.mission.end
        mode: GenericMode = {"land": "land", "hold": "hold", "rtl": "return"}[action]  # type: ignore[assignment]
        # Also anything armed: a vehicle stopped mid-arm or mid-takeoff must come down too.
        targets = [
            fv
            for fv in self.vehicles
            if fv.streaming or fv.status in ("stale", "fenced") or fv.state.armed
        ]
        results = await asyncio.gather(
            *(self._end(fv, mode) for fv in targets), return_exceptions=True
        )
        for fv, r in zip(targets, results, strict=True):
            if isinstance(r, Exception):  # a bug, not a vehicle's refusal: say so loudly
                log.error("%s: ending the flight failed", fv.spec.id, exc_info=r)
                self.network.report(f"{fv.spec.id}: ending the flight failed: {r!r}")

    async def _end(self, fv: FlockVehicle, mode: GenericMode) -> None:
        held = fv.status in ("stale", "fenced")
        limit = self.mission.phases.mode
        if held:
            # Unreachable or already acting on a failsafe: one try, short.
            limit = PhaseLimit(min(limit.timeout_s, 2.0), 0)
        try:
            # Results name the action (land / hold / return); limits come from phases.mode.
            await self._phase(fv, mode, lambda f, _lim: self._finish(f, mode, limit), "mode")
            if not held and fv.status != "failed":  # a failed vehicle stays reported failed
                fv.status = "done"
        except _PhaseError as err:
            fv.reason = fv.reason or str(err)
            self.network.report(f"{fv.spec.id}: {err}")
            if not held:
                fv.status = "failed"

    async def _finish(self, fv: FlockVehicle, mode: GenericMode, limit: PhaseLimit) -> tuple[int, str]:
        attempts, detail = await self._set_mode(fv, mode, limit)
        if fv.streaming:
            fv.status = "done"  # out of offboard: stop the setpoint stream
        if mode != "land":
            return attempts, detail
        s = fv.state
        land = self.mission.phases.land
        if not await self.network.wait_for(
            lambda: s.landed_state == _ON_GROUND or not s.armed, land.timeout_s
        ):
            raise _PhaseError(
                PhaseResult("land", False, attempts, f"not on the ground after {land.timeout_s:g} s")
            )
        if s.armed:
            # PX4 and ArduPilot disarm by themselves after landing; ask anyway, confirm it.
            await self._confirmed(
                fv, "land", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), lambda: not s.armed,
                PhaseLimit(5.0, land.retries),
            )  # fmt: skip
        return attempts, detail

    # ------------------------------------------------------------ failsafes

    def _on_failsafe(self, fv: FlockVehicle, action: str, reason: str) -> None:
        mode: GenericMode = {"land": "land", "hold": "hold", "rtl": "return"}.get(action, "hold")  # type: ignore[assignment]
        self._spawn(self._best_effort_mode(fv, mode))

    async def _best_effort_mode(self, fv: FlockVehicle, mode: GenericMode) -> None:
        try:
            await self._set_mode(fv, mode, PhaseLimit(2.0, 1))
        except _PhaseError as err:
            log.warning("%s: could not command %s: %s", fv.spec.id, mode, err)

    def _spawn(self, coro: Awaitable[Any]) -> None:
        task: asyncio.Task[Any] = asyncio.ensure_future(coro)
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    # ------------------------------------------------------------ reporting

    def snapshot(self) -> SwarmSnapshot:
        now = self.clock.now()
        rec = self.loop.last_record
        out = []
        for i, fv in enumerate(self.vehicles):
            s = fv.state
            pos = (0.0, 0.0, 0.0)
            vel = (0.0, 0.0, 0.0)
            if rec is not None:
                pos = tuple(float(x) for x in rec.position_ned_m[i])  # type: ignore[assignment]
                vel = tuple(float(x) for x in rec.velocity_ned_m_s[i])  # type: ignore[assignment]
            out.append(
                VehicleSnapshot(
                    vehicle_id=fv.spec.id,
                    system_id=fv.spec.system_id,
                    phase=fv.phase if fv.status not in ("stale", "fenced", "failed") else fv.status,
                    mode=fv.profile.mode_name(s.custom_mode),
                    armed=s.armed,
                    position_ned_m=pos,
                    velocity_ned_m_s=vel,
                    neighbour_count=fv.neighbour_count,
                    link_quality=s.stats.quality,
                    heartbeat_age_s=min(s.heartbeat_age_s(now), 1e9),
                    stale=fv.status == "stale",
                    lost=fv.lost,
                    crashed=fv.status == "failed" and fv.reason.startswith("disarmed in flight"),
                    arrived=fv.arrived,
                )
            )
        return SwarmSnapshot(
            time_s=now,
            elapsed_s=now - self._t0,
            vehicles=tuple(out),
            compactness_m=self.loop.compactness_m,
            waypoint_index=self.loop.waypoint_index,
            waypoint_count=len(self.mission.waypoints),
            phase="flock" if self.loop.flocking else "",
        )

    def _report(self) -> FlightReport:
        now = self.clock.now()
        flock_s = 0.0
        if self._flock_t0 is not None:
            flock_s = (self._flock_t1 or now) - self._flock_t0
        return FlightReport(
            mission=self.mission.name,
            vehicles=[
                VehicleReport(
                    vehicle_id=fv.spec.id,
                    system_id=fv.spec.system_id,
                    phases=self.results[fv.spec.id],
                    status=fv.status,
                    arrived=fv.arrived,
                    lost=fv.lost,
                    reason=fv.reason,
                    setpoints_sent=fv.setpoints_sent,
                )
                for fv in self.vehicles
            ],
            completed=self.loop.done,
            stop_reason=self.stop_reason,
            duration_s=now - self._t0,
            flock_duration_s=flock_s,
            waypoints_reached=self.loop.waypoint_index + (1 if self.loop.done else 0),
            mean_compactness_m=self.loop.mean_compactness_m,
            min_separation_m=self.loop.min_separation_m,
            timing=self.loop.timing.summary(),
            problems=list(self.network.problems),
        )

