"""The per-vehicle transition table: hand-picked paths, then a hypothesis rule-based machine.

The machine fires any event in any order at one vehicle's state machine (as a
lossy link, a racing operator and a dying task could) and checks the table's
promises after every step.
"""

from __future__ import annotations

import itertools

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from swarmctl.vehicle_fsm import (
    AIRBORNE,
    TABLE,
    Action,
    Event,
    EventKind,
    State,
    StopAction,
    VehicleFsm,
)

E = EventKind
ACTIONS: tuple[StopAction, ...] = ("land", "hold", "rtl")


def _flying() -> VehicleFsm:
    f = VehicleFsm()
    f.apply(Event(E.START))
    for s in (State.CONNECTING, State.PREFLIGHT, State.ARMING, State.TAKING_OFF, State.ENTERING):
        f.apply(Event(E.PHASE_OK, for_state=s))
    assert f.state is State.FLOCKING
    return f


def test_the_preparation_sequence_runs_each_phase_in_turn():
    f = VehicleFsm()
    assert f.apply(Event(E.START)).actions == (Action.RUN_CONNECT,)
    actions = [f.apply(Event(E.PHASE_OK, for_state=f.state)).actions for _ in range(4)]
    assert actions == [(Action.RUN_PREFLIGHT,), (Action.RUN_ARM,), (Action.RUN_TAKEOFF,), (Action.RUN_ENTER,)]
    f.apply(Event(E.PHASE_OK, for_state=State.ENTERING))
    assert f.state is State.FLOCKING


def test_an_operator_land_survives_the_end_action_hold():
    f = _flying()
    t = f.apply(Event(E.OPERATOR, "land"))
    assert t.after is State.LANDING and t.command == "land"
    t = f.apply(Event(E.MISSION_END, "hold"))
    assert t.after is State.LANDING and t.command is None and not t.actions


def test_an_operator_hold_is_final_for_the_end_action_but_not_for_a_shutdown_land():
    f = _flying()
    f.apply(Event(E.OPERATOR, "hold"))
    assert f.apply(Event(E.MISSION_END, "land")).after is State.HOLDING
    assert f.apply(Event(E.SHUTDOWN, "land")).after is State.LANDING


def test_an_operator_hold_resumed_rejoins_the_flock_and_the_end_action_applies_again():
    f = _flying()
    f.apply(Event(E.OPERATOR, "hold"))
    t = f.apply(Event(E.RESUME, reason="operator command resume"))
    assert t.after is State.REJOINING and Action.RUN_ENTER in t.actions and Action.CANCEL in t.actions
    assert f.intent is None
    assert f.apply(Event(E.PHASE_OK, for_state=State.REJOINING)).after is State.FLOCKING
    assert f.apply(Event(E.MISSION_END, "land")).after is State.LANDING  # no hold intent left


def test_resume_means_nothing_outside_a_hold():
    for state_of in (lambda f: None, lambda f: f.apply(Event(E.OPERATOR, "land"))):
        f = _flying()
        state_of(f)
        before = f.state
        t = f.apply(Event(E.RESUME))
        assert t.after is before and not t.actions


def test_a_stale_vehicle_is_held_and_rejoins_when_its_telemetry_returns():
    f = _flying()
    t = f.apply(Event(E.TELEMETRY_STALE, "hold", "telemetry 1.2 s old"))
    assert t.after is State.STALE and t.command == "hold" and f.reason == "telemetry 1.2 s old"
    t = f.apply(Event(E.TELEMETRY_RECOVERED))
    assert t.after is State.REJOINING and Action.RUN_ENTER in t.actions
    assert f.apply(Event(E.PHASE_OK, for_state=State.REJOINING)).after is State.FLOCKING


def test_a_stale_land_does_not_rejoin():
    f = _flying()
    assert f.apply(Event(E.TELEMETRY_STALE, "land")).after is State.LANDING
    assert f.apply(Event(E.TELEMETRY_RECOVERED)).after is State.LANDING


def test_a_lost_vehicle_heard_again_resumes_what_it_was_commanded():
    f = _flying()
    f.apply(Event(E.OPERATOR, "land"))
    f.apply(Event(E.HEARTBEAT_LOST))
    assert f.state is State.LOST
    t = f.apply(Event(E.HEARTBEAT_RECOVERED, "hold"))
    assert t.after is State.LANDING and t.command == "land"
    # ... and one lost from the flock comes back held, free to rejoin.
    g = _flying()
    g.apply(Event(E.HEARTBEAT_LOST))
    assert g.apply(Event(E.HEARTBEAT_RECOVERED, "hold")).after is State.STALE
    assert g.apply(Event(E.TELEMETRY_RECOVERED)).after is State.REJOINING


def test_disarmed_in_flight_is_a_failure_but_disarmed_after_landing_is_landed():
    f = _flying()
    assert f.apply(Event(E.DISARMED, reason="disarmed in flight")).after is State.FAILED
    g = _flying()
    g.apply(Event(E.OPERATOR, "land"))
    assert g.apply(Event(E.DISARMED)).after is State.LANDED


def test_a_phase_outcome_for_an_earlier_state_is_ignored():
    f = VehicleFsm()
    f.apply(Event(E.START))
    f.apply(Event(E.PHASE_OK, for_state=State.CONNECTING))
    f.apply(Event(E.PHASE_OK, for_state=State.PREFLIGHT))  # now ARMING
    f.apply(Event(E.OPERATOR, "land"))  # -> LANDING while the arm phase was finishing
    t = f.apply(Event(E.PHASE_OK, for_state=State.ARMING))
    assert t.after is State.LANDING and not t.actions


def test_failures_before_arming_only_report_and_failures_after_land():
    f = VehicleFsm()
    f.apply(Event(E.START))
    t = f.apply(Event(E.PHASE_FAILED, reason="connect: no heartbeat", for_state=State.CONNECTING))
    assert t.after is State.FAILED and Action.LAND not in t.actions
    g = _flying()
    g.state = State.TAKING_OFF
    t = g.apply(Event(E.PHASE_FAILED, reason="takeoff: no", for_state=State.TAKING_OFF))
    assert t.after is State.FAILED and t.command == "land"


def test_the_table_never_leaves_failed_or_landed_toward_arming():
    for (state, _kind), r in TABLE.items():
        if state in (State.FAILED, State.LANDED, State.CANCELLED):
            assert r.next in (state, "by_action") or r.next not in AIRBORNE
            assert Action.RUN_ARM not in r.actions and Action.RUN_TAKEOFF not in r.actions


# ---------------------------------------------------------------- the rule-based machine

_KINDS = [k for k in EventKind if k not in (E.PHASE_OK, E.PHASE_FAILED)]


class VehicleMachine(RuleBasedStateMachine):
    """Random event sequences against one vehicle; the invariants are the table's promises."""

    @initialize()
    def start(self) -> None:
        self.fsm = VehicleFsm()
        self.fsm.apply(Event(E.START))
        self.armed_after_failure = False
        self.landed_by_operator = False
        self.shutdown_seen = False

    def _apply(self, event: Event) -> None:
        before = self.fsm.state
        was_failed = before is State.FAILED
        t = self.fsm.apply(event)
        if was_failed and (Action.RUN_ARM in t.actions or Action.RUN_TAKEOFF in t.actions):
            self.armed_after_failure = True
        # Operator landed it, and nobody but the operator since: it must never be sent a hold.
        if event.kind is E.OPERATOR:
            self.landed_by_operator = event.action == "land"
        elif self.landed_by_operator:
            assert t.command != "hold", (before, event, t)
            assert t.command != "rtl", (before, event, t)
        if event.kind is E.SHUTDOWN and before in AIRBORNE:
            # Every airborne vehicle at shutdown gets the stop action, or already has one.
            assert t.command is not None or self.fsm.commanded is not None or t.after is State.LOST
            assert t.after in (State.LANDING, State.HOLDING, State.RETURNING, State.STALE, State.LOST), t

    @rule()
    def advance(self) -> None:
        """The running phase succeeds (so runs reach the flock often)."""
        self._apply(Event(E.PHASE_OK, for_state=self.fsm.state))

    @rule(ok=st.booleans())
    def phase_outcome(self, ok: bool) -> None:
        kind = E.PHASE_OK if ok else E.PHASE_FAILED
        self._apply(Event(kind, reason="" if ok else "phase failed", for_state=self.fsm.state))

    @rule(ok=st.booleans(), state=st.sampled_from(list(State)))
    def late_phase_outcome(self, ok: bool, state: State) -> None:
        kind = E.PHASE_OK if ok else E.PHASE_FAILED
        self._apply(Event(kind, for_state=state))

    @rule(kind=st.sampled_from(_KINDS), action=st.sampled_from(ACTIONS))
    def event(self, kind: EventKind, action: StopAction) -> None:
        self._apply(Event(kind, action, reason=str(kind)))

    @rule(lost=st.booleans())
    def heartbeat(self, lost: bool) -> None:
        self._apply(Event(E.HEARTBEAT_LOST if lost else E.HEARTBEAT_RECOVERED, "hold"))

    @rule(stale=st.booleans())
    def telemetry(self, stale: bool) -> None:
        self._apply(Event(E.TELEMETRY_STALE if stale else E.TELEMETRY_RECOVERED, "hold"))

    @rule(action=st.sampled_from(ACTIONS))
    def operator(self, action: StopAction) -> None:
        self._apply(Event(E.OPERATOR, action, reason="operator"))

    @rule(action=st.sampled_from(ACTIONS))
    def mission_end(self, action: StopAction) -> None:
        self._apply(Event(E.MISSION_END, action, reason="end"))

    @rule(action=st.sampled_from(ACTIONS))
    def shutdown(self, action: StopAction) -> None:
        self._apply(Event(E.SHUTDOWN, action, reason="shutdown"))

    @invariant()
    def a_failed_vehicle_is_never_armed_again(self) -> None:
        assert not self.armed_after_failure

    @invariant()
    def terminal_states_stay_put_except_a_failed_vehicle_commanded(self) -> None:
        history = self.fsm.history
        for a, b in itertools.pairwise(history):
            if a.after in (State.LANDED, State.CANCELLED):
                assert b.after is a.after, (a, b)
            if a.after is State.FAILED:
                assert b.after is State.FAILED, (a, b)

    @invariant()
    def streaming_only_in_the_flock_states(self) -> None:
        assert self.fsm.streaming == (self.fsm.state in (State.ENTERING, State.FLOCKING, State.REJOINING))


TestVehicleMachine = VehicleMachine.TestCase
TestVehicleMachine.settings = settings(max_examples=300, stateful_step_count=30, deadline=None)


def test_docs_architecture_shows_the_table_as_the_code_has_it():
    from pathlib import Path

    from swarmctl.vehicle_fsm import markdown_table

    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    shown = doc.split("<!-- state-table:begin -->\n", 1)[1].split("<!-- state-table:end -->", 1)[0]
    assert shown == markdown_table(), "regenerate with: python -m swarmctl.vehicle_fsm"
