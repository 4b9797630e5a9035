"""The flight supervisor: one state machine per vehicle, every task in one TaskGroup.

Owns a flight from open links to the last confirmed stop command. Events from
the control loop (a detector), from phase tasks and from the operator all go
through :meth:`Flight.dispatch`, which applies the vehicle's transition table
(:mod:`swarmctl.vehicle_fsm`) and carries out the actions it names. Per vehicle
there is one command slot: a new phase or stop command cancels the one running
(the newest intent wins) and waits for it to end before it sends anything.

Every task lives in one ``asyncio.TaskGroup`` with a name. A task that dies
(an exception in a tick, a bug in a phase) is reported loudly and ends the
flight: every airborne vehicle gets the stop action, and the report carries
the error (exit status 4). A watchdog notices a control loop that stopped
ticking.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import sys
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from dataclasses import replace
from typing import Any

from swarmctl.control import ControlLoop, FlockVehicle
from swarmctl.errors import LinkError
from swarmctl.flight.phases import PhaseError, Phases
from swarmctl.flight.report import FlightReport, PhaseResult, VehicleReport
from swarmctl.link.autopilots import profile_for
from swarmctl.link.clock import Clock
from swarmctl.link.network import Network
from swarmctl.mission import Mission, PhaseLimit
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.urls import UrlError, parse_url
from swarmctl.vehicle_fsm import (
    Action,
    Event,
    EventKind,
    State,
    StopAction,
    Transition,
)

__all__ = ["Flight", "FlightTaskError"]

log = logging.getLogger(__name__)

_PREPARING = frozenset({State.CONNECTING, State.PREFLIGHT, State.ARMING, State.TAKING_OFF, State.ENTERING})
_WATCHDOG_PERIODS = 3.0  # no tick for this many periods: the control loop has stopped
_WATCHDOG_MIN_WALL_S = 0.3  # ... but never less than this much wall time (a loaded machine)
_STOP_ACTIONS: tuple[StopAction, ...] = ("land", "hold", "rtl")
_LIMIT_OF = {"land": "mode", "hold": "mode", "return": "mode"}  # stop commands: phases.mode's limits


def _as_stop_action(action: str | None) -> StopAction | None:
    if action is None:
        return None
    for known in _STOP_ACTIONS:
        if action == known:
            return known
    raise ValueError(f"unknown stop action {action!r}; expected land, hold or rtl")


class FlightTaskError(Exception):
    """A flight task ended with an exception; the flight stops."""


class _Slot:
    """One vehicle's command slot: at most one phase or stop command runs at a time."""

    def __init__(self) -> None:
        self.task: asyncio.Task[None] | None = None

    @property
    def busy(self) -> bool:
        return self.task is not None and not self.task.done()


class Flight:
    """One flight of a mission over an open :class:`Network`. ``await flight.run()``."""

    def __init__(self, mission: Mission, network: Network, clock: Clock | None = None) -> None:
        self.mission = mission
        self.network = network
        self.clock = clock or network.clock
        self.vehicles: list[FlockVehicle] = []
        self.results: dict[str, list[PhaseResult]] = {}
        # Link trust: no position sample may imply more than twice the mission's top speed
        # (and never less than the default, 20 m/s: autopilot modes fly faster than the law).
        limits = network.trust_limits
        top_m_s = 2.0 * mission.flocking.params.max_speed
        if top_m_s > limits.max_speed_m_s:
            network.trust_limits = replace(limits, max_speed_m_s=top_m_s)
        for spec in mission.vehicles:
            profile = profile_for(spec.autopilot)
            state = network.expect(spec.system_id, profile.mav_autopilot)
            self.vehicles.append(FlockVehicle(spec, profile, state, altitude_m=spec.altitude_m))
            self.results[spec.id] = []
        self.loop = ControlLoop(mission, network, self.vehicles, self.clock, emit=self.dispatch)
        self.phases = Phases(mission, network, self.clock, self.loop.period_s, self._spawn)
        self._slots = {fv.spec.id: _Slot() for fv in self.vehicles}
        self._stop = asyncio.Event()
        self._stop_action: StopAction | None = None
        self.stop_reason = ""
        self.fatal: list[str] = []
        self._tg: asyncio.TaskGroup | None = None
        self._loop_task: asyncio.Task[None] | None = None
        self._pending: list[tuple[str, Coroutine[Any, Any, None]]] = []
        self._t0 = 0.0
        self._flock_t0: float | None = None
        self._flock_t1: float | None = None
        self.on_transition: list[Callable[[FlockVehicle, Transition], None]] = []

    # ------------------------------------------------------------ operator

    def request_stop(self, action: str | None = None, reason: str = "operator") -> None:
        """End the flight now: every airborne vehicle gets ``action`` (default: the mission's end)."""
        if action is not None and action not in _STOP_ACTIONS:
            raise ValueError(f"unknown stop action {action!r}; expected land, hold or rtl")
        if self._stop.is_set():
            return
        self._stop_action = _as_stop_action(action)
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()

    def command_vehicle(self, vehicle_id: str, action: str) -> None:
        """An operator command for one vehicle: it leaves the flock and lands / holds / returns.

        The command is the vehicle's operator intent: the mission's end action never overrides it.
        """
        if action not in _STOP_ACTIONS:
            raise ValueError(f"unknown action {action!r}; expected land, hold or rtl")
        fv = next((f for f in self.vehicles if f.spec.id == vehicle_id), None)
        if fv is None:
            raise ValueError(f"no vehicle {vehicle_id!r} in this mission")
        self.dispatch(fv, Event(EventKind.OPERATOR, _as_stop_action(action), f"operator command {action}"))

    def resume(self, vehicle_id: str | None = None) -> list[str]:
        """The operator's "rejoin the flock" for a vehicle it held (None: every such vehicle).

        Only while the flock flies, and only for a vehicle held by an operator command
        (a fence or a failed rejoin holds for a reason the operator has not seen to).
        Returns the ids resumed; ValueError (one line) when there is none to resume.
        """
        if not self.loop.flocking or self._stop.is_set():
            raise ValueError("resume: the flock is not flying (the flight is ending or has not begun)")
        if vehicle_id is not None:
            fv = next((f for f in self.vehicles if f.spec.id == vehicle_id), None)
            if fv is None:
                raise ValueError(f"no vehicle {vehicle_id!r} in this mission")
            candidates = [fv]
        else:
            candidates = list(self.vehicles)
        held = [fv for fv in candidates if fv.fsm.state is State.HOLDING and fv.fsm.intent == "hold"]
        if not held:
            who = vehicle_id or "no vehicle"
            raise ValueError(f"resume: {who} is not held by an operator's hold command")
        for fv in held:
            self.dispatch(fv, Event(EventKind.RESUME, reason="operator command resume"))
        return [fv.spec.id for fv in held]

    # ------------------------------------------------------------ the one place states change

    def dispatch(self, fv: FlockVehicle, event: Event) -> None:
        """Apply ``event`` to ``fv``'s state machine and carry out the actions of the transition."""
        t = fv.fsm.apply(event)
        if not t.actions and t.before == t.after:
            return
        if t.before != t.after:
            log.info("%s: %s --%s--> %s", fv.spec.id, t.before, event.kind, t.after)
        if t.after is State.FLOCKING and t.before is State.REJOINING:
            fv.rejoined += 1
        for hook in self.on_transition:
            hook(fv, t)
        for action in t.actions:
            self._act(fv, action, t)

    def _act(self, fv: FlockVehicle, action: Action, t: Transition) -> None:
        vid = fv.spec.id
        if action is Action.REPORT:
            text = t.event.reason or str(t.event.kind)
            what = f"{text}; commanded {t.command}" if t.command else text
            self.network.report(f"{vid}: {what} ({t.before} -> {t.after})")
        elif action is Action.CANCEL:
            slot = self._slots[vid]
            if slot.busy and slot.task is not asyncio.current_task():
                assert slot.task is not None
                slot.task.cancel()
        elif action in (Action.COMMAND, Action.LAND, Action.HOLD):
            if t.command is not None:
                short = t.before in (State.STALE, State.LOST) or t.after is State.LOST
                self._run(fv, t.after, t.command, self._stop_command(fv, t.after, t.command, short))
        else:
            self._run(fv, t.after, str(action), self._steps(fv, t.after, self._steps_of(fv, action)))

    def _steps_of(
        self, fv: FlockVehicle, action: Action
    ) -> list[tuple[str, Callable[[FlockVehicle, PhaseLimit], Awaitable[tuple[int, str]]]]]:
        ph = self.phases
        if action is Action.RUN_CONNECT:
            return [("connect", ph.connect)]
        if action is Action.RUN_PREFLIGHT:
            return [("preflight", ph.preflight)]
        if action is Action.RUN_ARM:
            if fv.profile.flock_mode_before_arm:  # ArduPilot: GUIDED before arming and take-off
                return [("mode", ph.flock_mode), ("arm", ph.arm)]
            return [("arm", ph.arm)]
        if action is Action.RUN_TAKEOFF:
            return [("takeoff", ph.takeoff)]
        if action is Action.RUN_ENTER:
            return [("mode", ph.enter)]
        raise AssertionError(f"no phase for {action}")

    def _run(self, fv: FlockVehicle, for_state: State, name: str, coro: Coroutine[Any, Any, None]) -> None:
        """Start ``coro`` in the vehicle's slot once whatever ran there has ended (newest wins)."""
        slot = self._slots[fv.spec.id]
        previous = slot.task

        async def serialised() -> None:
            if previous is not None and not previous.done() and previous is not asyncio.current_task():
                previous.cancel()
                await asyncio.wait([previous])
            await coro

        slot.task = self._spawn(f"{fv.spec.id}:{name}", serialised())

    async def _phase(
        self,
        fv: FlockVehicle,
        for_state: State,
        name: str,
        body: Callable[[FlockVehicle, PhaseLimit], Awaitable[tuple[int, str]]],
    ) -> None:
        await self._steps(fv, for_state, [(name, body)])

    async def _steps(
        self,
        fv: FlockVehicle,
        for_state: State,
        steps: list[tuple[str, Callable[[FlockVehicle, PhaseLimit], Awaitable[tuple[int, str]]]]],
    ) -> None:
        """Run the steps of one state's action in order, recording each; then PHASE_OK / PHASE_FAILED."""
        for name, body in steps:
            fv.phase = name
            limit = self.mission.phases.get(_LIMIT_OF.get(name, name))
            t0 = self.clock.now()
            try:
                attempts, detail = await body(fv, limit)
            except PhaseError as err:
                err.result.phase = name
                err.result.duration_s = self.clock.now() - t0
                self.results[fv.spec.id].append(err.result)
                self.dispatch(fv, Event(EventKind.PHASE_FAILED, reason=str(err), for_state=for_state))
                return
            self.results[fv.spec.id].append(
                PhaseResult(name, True, attempts, detail, self.clock.now() - t0)
            )
        self.dispatch(fv, Event(EventKind.PHASE_OK, for_state=for_state))

    async def _stop_command(
        self, fv: FlockVehicle, for_state: State, action: StopAction, short: bool
    ) -> None:
        name = {"land": "land", "hold": "hold", "rtl": "return"}[action]

        async def body(f: FlockVehicle, _limit: PhaseLimit) -> tuple[int, str]:
            return await self.phases.stop(f, action, short=short)

        await self._phase(fv, for_state, name, body)

    # ------------------------------------------------------------ tasks

    def _spawn(self, name: str, coro: Awaitable[Any]) -> asyncio.Task[None]:
        """A named task in the flight's TaskGroup; its death is reported and stops the flight."""

        async def guarded() -> None:
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception as err:  # a bug or an unexpected failure: loud, and the flight ends
                self._task_died(name, err)

        if self._tg is None:
            raise RuntimeError("flight tasks start only inside Flight.run")
        return self._tg.create_task(guarded(), name=name)

    def _task_died(self, name: str, err: BaseException) -> None:
        text = f"flight task {name!r} died: {type(err).__name__}: {err}"
        log.critical("%s", text, exc_info=err)
        print(f"swarmctl fly: {text}; stopping every vehicle", file=sys.stderr)
        self.network.report(text)
        self.fatal.append(text)
        self.request_stop(None, reason=text)

    async def _watchdog(self) -> None:
        limit_s = max(_WATCHDOG_PERIODS * self.loop.period_s, _WATCHDOG_MIN_WALL_S / self.clock.wall_s(1.0))
        while True:
            await self.clock.sleep(self.loop.period_s)
            if self._loop_task is not None and self._loop_task.done():
                return  # it ended (and, if it died, said so): nothing left to watch
            last = self.loop.last_tick_s
            if last is not None and self.clock.now() - last > limit_s:
                raise FlightTaskError(f"control loop stopped ticking (no tick for {limit_s:g} s)")

    # ------------------------------------------------------------ the flight

    async def run(self, background: Mapping[str, Coroutine[Any, Any, None]] | None = None) -> FlightReport:
        """Fly; ``background``: more named tasks for the flight's lifetime (telemetry, view)."""
        # What start-up built (modules, the mission, the links; in a test process, every
        # earlier test's leftovers) is frozen out of the cyclic GC's reach for the flight
        # (gc.freeze): a full collection then scans what the flight allocates, not the
        # whole heap, so it cannot stall the control loop for a sizeable part of a tick.
        gc.collect()
        gc.freeze()
        try:
            return await self._run_tasks(background)
        finally:
            gc.unfreeze()

    async def _run_tasks(self, background: Mapping[str, Coroutine[Any, Any, None]] | None) -> FlightReport:
        self._t0 = self.clock.now()
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            loop_task = self._loop_task = self._spawn("control-loop", self.loop.run(lambda: False))
            side = [self._spawn("watchdog", self._watchdog())]
            side += [self._spawn(name, coro) for name, coro in (background or {}).items()]
            try:
                await self._fly()
            finally:
                loop_task.cancel()
                for task in side:
                    task.cancel()
                for slot in self._slots.values():
                    if slot.busy:
                        assert slot.task is not None
                        slot.task.cancel()
        self._tg = None
        return self._report()

    async def _fly(self) -> None:
        await self._open_links()
        for fv in self.vehicles:
            if fv.fsm.state is State.CONNECTING:
                self.dispatch(fv, Event(EventKind.START))
        await self._wait(lambda: all(fv.fsm.state not in _PREPARING for fv in self.vehicles)
                         or self._aborting())  # fmt: skip
        flying = [fv for fv in self.vehicles if fv.fsm.state is State.FLOCKING]
        failed = [fv for fv in self.vehicles if fv.fsm.state is State.FAILED]
        fs = self.mission.failsafe
        if self._stop.is_set():
            pass
        elif failed and fs.abort_on_vehicle_failure:
            self.stop_reason = f"{failed[0].spec.id} failed {failed[0].phase}; mission aborts"
        elif len(flying) < fs.min_vehicles:
            self.stop_reason = f"only {len(flying)} vehicle(s) ready, mission needs {fs.min_vehicles}"
        else:
            await self._flock()
        await self._end_all()

    def _aborting(self) -> bool:
        if self._stop.is_set():
            return True
        return self.mission.failsafe.abort_on_vehicle_failure and any(
            fv.fsm.state is State.FAILED for fv in self.vehicles
        )

    async def _wait(self, done: Callable[[], bool], timeout_s: float | None = None) -> bool:
        deadline = None if timeout_s is None else self.clock.now() + timeout_s
        while not done():
            if deadline is not None and self.clock.now() >= deadline:
                return False
            await self.clock.sleep(self.loop.period_s)
        return True

    async def _open_links(self) -> None:
        for url, specs in self.mission.links().items():
            try:
                await self.network.open(parse_url(url))
            except (LinkError, UrlError) as err:
                for spec in specs:
                    fv = next(f for f in self.vehicles if f.spec.id == spec.id)
                    self.results[spec.id].append(PhaseResult("connect", False, 1, str(err)))
                    self.dispatch(fv, Event(EventKind.PHASE_FAILED, reason=f"connect: {err}",
                                            for_state=State.CONNECTING))  # fmt: skip

    async def _flock(self) -> None:
        self.loop.flocking = True
        self._flock_t0 = self.clock.now()
        log.info("flocking with %d vehicle(s)", sum(fv.fsm.state is State.FLOCKING for fv in self.vehicles))
        timeout_s = self.mission.phases.flock.timeout_s
        in_flock = (State.FLOCKING, State.REJOINING, State.STALE)
        while not self._stop.is_set():
            if self.loop.done:
                self.stop_reason = "flock reached the last waypoint"
                break
            flying = sum(fv.fsm.state in in_flock for fv in self.vehicles)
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
        """The end action (or the stop action) for every vehicle, then wait for the confirmations."""
        if self._stop.is_set():
            kind = EventKind.SHUTDOWN
            action: StopAction = self._stop_action or self.mission.end
        else:
            kind, action = EventKind.MISSION_END, self.mission.end
        for fv in self.vehicles:
            self.dispatch(fv, Event(kind, action, self.stop_reason))
        land, mode = self.mission.phases.land, self.mission.phases.mode
        bound_s = land.timeout_s + (mode.timeout_s + 5.0) * (1 + max(land.retries, mode.retries)) + 5.0
        settled = await self._wait(lambda: not any(s.busy for s in self._slots.values()), bound_s)
        if not settled:
            self.network.report(f"stop commands not confirmed within {bound_s:g} s")

    # ------------------------------------------------------------ reporting

    def _failure(self, fv: FlockVehicle) -> str:
        """Why ``fv`` did not finish its mission ("" when it did)."""
        state = fv.fsm.state
        if state is State.FAILED or state is State.LOST:
            return fv.fsm.reason or str(state)
        if fv.lost:
            return "lost during the flight"
        if any(t.after in (State.STALE,) for t in fv.fsm.history) and not fv.arrived:
            return fv.fsm.reason or "left the flock: telemetry stale"
        fence = [t.event.reason for t in fv.fsm.history
                 if t.event.kind is EventKind.FENCE_BREACH and t.before != t.after]  # fmt: skip
        if fence:
            return f"geofence: {fence[0]}"
        if self.loop.done and not fv.arrived and fv.fsm.intent is None and state is not State.CANCELLED:
            return f"did not arrive (ended {state})"
        return ""

    def snapshot(self) -> SwarmSnapshot:
        now = self.clock.now()
        rec = self.loop.last_record
        zero = (0.0, 0.0, 0.0)
        # one conversion of the arrays to Python floats, not one per element (250 vehicles)
        positions: list[list[float]] = [] if rec is None else rec.position_ned_m[:, :3].tolist()
        velocities: list[list[float]] = [] if rec is None else rec.velocity_ned_m_s[:, :3].tolist()
        out = []
        for i, fv in enumerate(self.vehicles):
            s = fv.state
            pos: tuple[float, float, float] = zero
            vel: tuple[float, float, float] = zero
            if rec is not None:
                pos = tuple(positions[i])  # type: ignore[assignment]
                vel = tuple(velocities[i])  # type: ignore[assignment]
            state = fv.fsm.state
            out.append(
                VehicleSnapshot(
                    vehicle_id=fv.spec.id,
                    system_id=fv.spec.system_id,
                    phase=str(state),
                    mode=fv.profile.mode_name(s.custom_mode),
                    armed=s.armed,
                    position_ned_m=pos,
                    velocity_ned_m_s=vel,
                    neighbour_count=fv.neighbour_count,
                    link_quality=s.stats.quality,
                    heartbeat_age_s=min(s.heartbeat_age_s(now), 1e9),
                    stale=state is State.STALE,
                    lost=state is State.LOST,
                    crashed=state is State.FAILED and fv.fsm.reason.startswith("disarmed in flight"),
                    arrived=fv.arrived,
                    telemetry_age_s=None if s.global_position is None else s.position_age_s(now),
                    rtt_s=s.rtt_s,
                    guard_interventions=fv.guard_interventions,
                    rejected=s.rejected_total,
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
            bad_packets=self.network.bad_packets,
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
                    status=str(fv.fsm.state),
                    arrived=fv.arrived,
                    lost=fv.lost,
                    reason=fv.fsm.reason,
                    setpoints_sent=fv.setpoints_sent,
                    failure=self._failure(fv),
                    rejoined=fv.rejoined,
                    guard_interventions=fv.guard_interventions,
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
            fatal=list(self.fatal),
        )

