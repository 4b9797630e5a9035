"""One state machine per vehicle: the states, the events, and the one transition table.

The table is the specification of what the controller does with a vehicle. The
control loop and the phase tasks only *report* events; :meth:`VehicleFsm.apply`
is the one place a vehicle's state changes, and it answers with the actions the
supervisor (:mod:`swarmctl.flight.supervisor`) must carry out. Pure and synchronous:
no I/O, no clock, so it is tested on its own (a hypothesis rule-based machine).

Rules the table encodes (and the tests check):

- operator intent is final for the mission's end action: a vehicle an operator
  commanded keeps that command when the mission ends;
- a landing is never turned into anything else except by an operator's command
  for that vehicle;
- a failed vehicle is never armed again (no transition leaves FAILED toward
  ARMING, and no action from FAILED arms);
- at shutdown every airborne vehicle gets a stop action (land, hold or return),
  or already has one;
- a vehicle held because its telemetry went stale rejoins the flock when its
  telemetry returns (STALE -> REJOINING -> FLOCKING), and one an operator held
  rejoins when the operator resumes it (HOLDING -> REJOINING -> FLOCKING; the
  supervisor sends RESUME only for an operator's hold while the flock flies).

Events that come for an earlier state (``Event.for_state``; e.g. a phase task
that finished just as an operator command moved the vehicle on) are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

__all__ = [
    "AIRBORNE",
    "MONITORED",
    "STREAMING",
    "TABLE",
    "TERMINAL",
    "Action",
    "Event",
    "EventKind",
    "Rule",
    "State",
    "StopAction",
    "VehicleFsm",
    "markdown_table",
    "stop_state",
]

StopAction = Literal["land", "hold", "rtl"]


class State(StrEnum):
    CONNECTING = "connecting"  # waiting for a heartbeat (the initial state)
    PREFLIGHT = "preflight"  # streams, position, home, sensors, the autopilot's failsafes
    ARMING = "arming"  # (ArduPilot: GUIDED first) arm, confirmed by the heartbeat
    TAKING_OFF = "taking_off"  # NAV_TAKEOFF until the altitude is reached
    ENTERING = "entering"  # setpoints streaming; switching to OFFBOARD / GUIDED
    FLOCKING = "flocking"  # in the flock: the law's setpoints
    STALE = "stale"  # out of the flock, held: its telemetry is too old
    REJOINING = "rejoining"  # telemetry back: streaming again, re-entering OFFBOARD / GUIDED
    HOLDING = "holding"  # commanded to hold (operator, end action, fence)
    LANDING = "landing"  # commanded to land; ends on the ground, disarmed
    RETURNING = "returning"  # commanded to return to launch
    LANDED = "landed"  # on the ground and disarmed after flying
    FAILED = "failed"  # a phase failed or it was disarmed in flight; never armed again
    LOST = "lost"  # no heartbeat: the autopilot's own failsafe is in charge
    CANCELLED = "cancelled"  # stopped before it armed; never flew


class EventKind(StrEnum):
    START = "start"  # the flight begins (links open)
    PHASE_OK = "phase_ok"  # the action running for ``for_state`` succeeded
    PHASE_FAILED = "phase_failed"  # ... or failed (``reason`` says why)
    TELEMETRY_STALE = "telemetry_stale"  # position sample too old (action: the stale action)
    TELEMETRY_RECOVERED = "telemetry_recovered"  # fresh samples again, steadily
    HEARTBEAT_LOST = "heartbeat_lost"
    HEARTBEAT_RECOVERED = "heartbeat_recovered"  # (action: the stale action, to take it back)
    DISARMED = "disarmed"  # armed -> disarmed seen in the heartbeat
    FENCE_BREACH = "fence_breach"  # (action: the fence action)
    SEPARATION_BREACH = "separation_breach"  # closer than failsafe.min_separation_m to another
    OPERATOR = "operator"  # a command for this vehicle (action: land / hold / rtl)
    RESUME = "resume"  # the operator's "rejoin the flock" for a vehicle it held
    MISSION_END = "mission_end"  # the flight is over (action: the mission's end action)
    SHUTDOWN = "shutdown"  # signal, operator stop, dead task (action: the stop action)


class Action(StrEnum):
    RUN_CONNECT = "run_connect"
    RUN_PREFLIGHT = "run_preflight"
    RUN_ARM = "run_arm"
    RUN_TAKEOFF = "run_takeoff"
    RUN_ENTER = "run_enter"  # stream setpoints, then OFFBOARD / GUIDED
    CANCEL = "cancel"  # stop whatever runs for this vehicle (a phase, a command)
    COMMAND = "command"  # the event's stop action, resolved against operator intent
    LAND = "land"
    HOLD = "hold"
    REPORT = "report"  # tell the operator (screen, log, summary)


# The sentinel next state "whatever the stop action says" (land/hold/rtl).
ByAction = Literal["by_action"]
BY_ACTION: ByAction = "by_action"


@dataclass(frozen=True)
class Rule:
    next: State | ByAction
    actions: tuple[Action, ...] = ()


@dataclass(frozen=True)
class Event:
    kind: EventKind
    action: StopAction | None = None  # for the kinds that command something
    reason: str = ""
    for_state: State | None = None  # phase outcomes: the state the phase ran for


S, E, A = State, EventKind, Action

_PRE_ARM = (S.CONNECTING, S.PREFLIGHT)
_IN_FLOCK_PHASES = (S.ENTERING, S.FLOCKING, S.REJOINING)
AIRBORNE: frozenset[State] = frozenset(
    {S.ARMING, S.TAKING_OFF, S.ENTERING, S.FLOCKING, S.STALE, S.REJOINING, S.HOLDING, S.LANDING,
     S.RETURNING}
)  # fmt: skip
"""States in which the vehicle is (or may be) armed and off the ground under our command."""
STREAMING: frozenset[State] = frozenset(_IN_FLOCK_PHASES)
"""States in which the control loop streams velocity setpoints to the vehicle."""
MONITORED: frozenset[State] = frozenset({*_IN_FLOCK_PHASES, S.STALE})
"""States in which telemetry age is watched (stale / recovered)."""
TERMINAL: frozenset[State] = frozenset({S.LANDED, S.FAILED, S.CANCELLED})


def _table() -> dict[tuple[State, EventKind], Rule]:
    t: dict[tuple[State, EventKind], Rule] = {}

    def on(states: State | tuple[State, ...], kind: EventKind, rule: Rule) -> None:
        for s in states if isinstance(states, tuple) else (states,):
            t[(s, kind)] = rule

    fail_land = Rule(S.FAILED, (A.REPORT, A.LAND))
    # The preparation sequence: each phase's success starts the next.
    on(S.CONNECTING, E.START, Rule(S.CONNECTING, (A.RUN_CONNECT,)))
    on(S.CONNECTING, E.PHASE_OK, Rule(S.PREFLIGHT, (A.RUN_PREFLIGHT,)))
    on(S.PREFLIGHT, E.PHASE_OK, Rule(S.ARMING, (A.RUN_ARM,)))
    on(S.ARMING, E.PHASE_OK, Rule(S.TAKING_OFF, (A.RUN_TAKEOFF,)))
    on(S.TAKING_OFF, E.PHASE_OK, Rule(S.ENTERING, (A.RUN_ENTER,)))
    on(S.ENTERING, E.PHASE_OK, Rule(S.FLOCKING))
    on(S.REJOINING, E.PHASE_OK, Rule(S.FLOCKING, (A.REPORT,)))
    on(_PRE_ARM, E.PHASE_FAILED, Rule(S.FAILED, (A.REPORT,)))
    # Armed (or maybe armed): a failure puts it down.
    on((S.ARMING, S.TAKING_OFF, S.ENTERING), E.PHASE_FAILED, fail_land)
    on(S.REJOINING, E.PHASE_FAILED, Rule(S.HOLDING, (A.REPORT, A.HOLD)))
    # Stop commands confirm (PHASE_OK) or do not (PHASE_FAILED).
    on(S.LANDING, E.PHASE_OK, Rule(S.LANDED))
    on((S.HOLDING, S.RETURNING, S.STALE), E.PHASE_OK, Rule(BY_ACTION))  # stays: mode confirmed
    on((S.LANDING, S.HOLDING, S.RETURNING), E.PHASE_FAILED, Rule(S.FAILED, (A.REPORT,)))
    on(S.STALE, E.PHASE_FAILED, Rule(S.STALE, (A.REPORT,)))  # unreachable: its own failsafe acts
    # Telemetry age, heartbeat, arming.
    on(_IN_FLOCK_PHASES, E.TELEMETRY_STALE, Rule(BY_ACTION, (A.REPORT, A.CANCEL, A.COMMAND)))
    on(S.STALE, E.TELEMETRY_RECOVERED, Rule(S.REJOINING, (A.REPORT, A.RUN_ENTER)))
    # Contact lost while getting ready: it does not join; land it, should it hear us again.
    on((S.ARMING, S.TAKING_OFF, S.ENTERING), E.HEARTBEAT_LOST, Rule(S.FAILED, (A.REPORT, A.CANCEL, A.LAND)))
    on((S.FLOCKING, S.STALE, S.REJOINING, S.HOLDING, S.LANDING, S.RETURNING), E.HEARTBEAT_LOST,
       Rule(S.LOST, (A.REPORT, A.CANCEL)))  # fmt: skip
    on(S.LOST, E.HEARTBEAT_RECOVERED, Rule(BY_ACTION, (A.REPORT, A.COMMAND)))
    crash = Rule(S.FAILED, (A.REPORT, A.CANCEL))
    # (TAKING_OFF: the take-off phase itself tells a disarm on the ground, re-armed once,
    # from one in the climb, a failure.)
    on((S.ENTERING, S.FLOCKING, S.STALE, S.REJOINING), E.DISARMED, crash)
    # Down and disarmed: the stop command still running sees it too and ends by itself.
    on((S.LANDING, S.RETURNING, S.HOLDING), E.DISARMED, Rule(S.LANDED))
    on(S.LOST, E.DISARMED, Rule(S.LANDED))
    on(S.ARMING, E.DISARMED, Rule(S.FAILED, (A.REPORT, A.CANCEL)))
    on(S.FLOCKING, E.FENCE_BREACH, Rule(BY_ACTION, (A.REPORT, A.COMMAND)))
    on(S.FLOCKING, E.SEPARATION_BREACH, Rule(S.FLOCKING, (A.REPORT,)))
    # Operator, end of mission, shutdown.
    on(_PRE_ARM, E.OPERATOR, Rule(S.CANCELLED, (A.CANCEL,)))
    on((*AIRBORNE, S.LOST), E.OPERATOR, Rule(BY_ACTION, (A.CANCEL, A.COMMAND)))
    on(S.FAILED, E.OPERATOR, Rule(S.FAILED, (A.COMMAND,)))
    on(S.HOLDING, E.RESUME, Rule(S.REJOINING, (A.CANCEL, A.RUN_ENTER)))
    for kind in (E.MISSION_END, E.SHUTDOWN):
        on(_PRE_ARM, kind, Rule(S.CANCELLED, (A.CANCEL,)))
        on(S.ARMING, kind, Rule(S.LANDING, (A.CANCEL, A.LAND)))  # on the ground: land = disarm
        on((S.TAKING_OFF, S.ENTERING, S.FLOCKING, S.STALE, S.REJOINING, S.HOLDING, S.RETURNING),
           kind, Rule(BY_ACTION, (A.CANCEL, A.COMMAND)))  # fmt: skip
        on(S.LANDING, kind, Rule(S.LANDING))  # never turned into a hold or a return
        on(S.LOST, kind, Rule(S.LOST, (A.COMMAND,)))  # try anyway; it may hear us
    return t


TABLE: dict[tuple[State, EventKind], Rule] = _table()
"""(state, event) -> rule. A pair not in the table: the event is ignored in that state."""


def stop_state(action: StopAction, *, stale: bool = False) -> State:
    """The state a stop action puts a vehicle in (a stale hold is STALE, so it may rejoin)."""
    if action == "land":
        return State.LANDING
    if action == "rtl":
        return State.RETURNING
    return State.STALE if stale else State.HOLDING


@dataclass(frozen=True)
class Transition:
    before: State
    event: Event
    after: State
    actions: tuple[Action, ...]
    command: StopAction | None  # the stop action COMMAND / LAND / HOLD sends, if any


@dataclass
class VehicleFsm:
    """One vehicle's state, operator intent and last commanded stop action."""

    state: State = State.CONNECTING
    intent: StopAction | None = None  # the operator's last command for this vehicle
    commanded: StopAction | None = None  # the last stop action sent (by anyone)
    reason: str = ""  # why it is failed / stale / lost / cancelled
    history: list[Transition] = field(default_factory=list)

    def apply(self, event: Event) -> Transition:
        """Apply ``event``; returns the transition (``actions`` empty when ignored)."""
        before = self.state
        rule = TABLE.get((before, event.kind))
        if rule is None or (event.for_state is not None and event.for_state is not before):
            return Transition(before, event, before, (), None)
        action = self._resolve(event)
        after: State
        if isinstance(rule.next, State):
            after = rule.next
        elif action is None:  # a mode confirmation: stay
            after = before
        else:
            after = stop_state(action, stale=self._stale_hold(event, action))
        actions = list(rule.actions)
        command: StopAction | None = None
        if Action.LAND in actions:
            command = "land"
        elif Action.HOLD in actions:
            command = "hold"
        elif Action.COMMAND in actions:
            command = action
            if command is None or (command == self.commanded and after == before):
                actions.remove(Action.COMMAND)  # already in force: do not resend
                command = None
        if event.kind is EventKind.OPERATOR and event.action is not None:
            self.intent = event.action
        elif event.kind is EventKind.RESUME:
            self.intent = None  # back under the law: the mission's end action applies again
        if command is not None:
            self.commanded = command
        if after is State.FLOCKING:
            self.commanded = None  # back under the law
        if event.reason and after != before:
            self.reason = event.reason
        self.state = after
        t = Transition(before, event, after, tuple(actions), command)
        self.history.append(t)
        return t

    def _stale_hold(self, event: Event, action: StopAction) -> bool:
        """Whether a hold is the stale hold (the vehicle may rejoin) rather than a final one."""
        if action != "hold":
            return False
        if event.kind is EventKind.TELEMETRY_STALE:
            return True
        # Heard again after a loss: it may rejoin unless something else had stopped it.
        return event.kind is EventKind.HEARTBEAT_RECOVERED and (
            self.commanded is None or self._was_stale
        )

    @property
    def _was_stale(self) -> bool:
        return next(
            (t.after is State.STALE for t in reversed(self.history) if t.after is not State.LOST), False
        )

    def _resolve(self, event: Event) -> StopAction | None:
        """The stop action an event asks for, after operator intent."""
        ending = event.kind in (EventKind.MISSION_END, EventKind.SHUTDOWN)
        if ending and self.commanded == "land":
            return "land"  # a landing is never turned into anything else but by the operator
        if event.kind is EventKind.MISSION_END and self.intent is not None:
            return self.intent  # operator intent is final for the end action
        if event.kind is EventKind.HEARTBEAT_RECOVERED:
            return self.commanded or event.action  # resume what it was doing, or take it back
        if event.kind is EventKind.PHASE_OK:
            return None
        return event.action

    @property
    def airborne(self) -> bool:
        return self.state in AIRBORNE

    @property
    def streaming(self) -> bool:
        return self.state in STREAMING


def markdown_table() -> str:
    """The transition table as Markdown, in state order (docs/architecture.md shows it)."""
    states, kinds = list(State), list(EventKind)
    lines = ["| state | event | next state | actions |", "|---|---|---|---|"]
    ordered = sorted(TABLE.items(), key=lambda kv: (states.index(kv[0][0]), kinds.index(kv[0][1])))
    for (state, kind), rule in ordered:
        nxt = "by action" if rule.next == BY_ACTION else str(rule.next)
        acts = ", ".join(str(a) for a in rule.actions) or "-"
        lines.append(f"| {state} | {kind} | {nxt} | {acts} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(markdown_table(), end="")
