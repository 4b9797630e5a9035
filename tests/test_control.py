"""Control loop units: shared frame, waypoints, detected events, fence, scheduling.

No sockets: vehicle states are filled in by hand and the network has no links, so
setpoints go nowhere; what is checked is what the loop decides.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
import pytest

from swarmctl.control import ControlLoop, FlockVehicle, shared_positions
from swarmctl.frames import GeoPoint, geodetic_from_ned
from swarmctl.link.autopilots import Px4Profile
from swarmctl.link.network import Network
from swarmctl.link.vehicle import GlobalPosition, SensedRanges, VehicleState
from swarmctl.mission import parse_mission
from swarmctl.vehicle_fsm import EventKind, State, VehicleFsm

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


def _mission(**extra: Any):
    doc: dict[str, Any] = {
        "origin": {"lat_deg": ORIGIN.lat_deg, "lon_deg": ORIGIN.lon_deg, "alt_m": ORIGIN.alt_m},
        "altitude_m": 10.0,
        "vehicles": [
            {"id": f"v{i}", "url": f"udpin://127.0.0.1:{15000 + i}", "system_id": i}
            for i in (1, 2, 3)
        ],
        "waypoints": [
            {"north_m": 20.0, "east_m": 0.0, "arrival_radius_m": 3.0},
            {"north_m": 40.0, "east_m": 0.0, "arrival_radius_m": 3.0},
        ],
        "flocking": {"scheme": "adaptive", "perception_radius_m": 10.0,
                     "separation_range_m": 4.0, "avoidance_range_m": 4.0, "max_speed_m_s": 3.0},
        "failsafe": {"stale_after_s": 1.0, "lost_after_s": 3.0},
    }  # fmt: skip
    doc.update(extra)
    return parse_mission(doc)


def _place(state: VehicleState, ned_m, now: float, velocity=(0.0, 0.0, 0.0)) -> None:
    lat, lon, alt = geodetic_from_ned(np.asarray(ned_m, dtype=float), ORIGIN)
    state.global_position = GlobalPosition(
        float(lat), float(lon), float(alt), -float(ned_m[2]), tuple(velocity), 0.0, now
    )
    state.last_heartbeat = now
    state.base_mode = 129


class _Clock:
    """Deterministic clock: every wake-up is ``late_s`` after the deadline asked for."""

    def __init__(self, late_s: float = 0.0) -> None:
        self.t = 100.0
        self.late_s = late_s
        self.extra: dict[int, float] = {}
        self.wakeups = 0

    def now(self) -> float:
        return self.t

    def wall_s(self, seconds: float) -> float:
        return seconds

    async def sleep(self, seconds: float) -> None:
        self.t += seconds
        await asyncio.sleep(0)

    async def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline) + self.late_s + self.extra.get(self.wakeups, 0.0)
        self.wakeups += 1
        await asyncio.sleep(0)


def _loop(mission, clock, positions, state=State.FLOCKING, events=None):
    """A loop over vehicles in ``state``; the events it reports go to ``events`` as (id, kind, action)."""
    net = Network(clock=clock)
    vehicles = []
    for spec, ned in zip(mission.vehicles, positions, strict=True):
        s = net.expect(spec.system_id)
        _place(s, ned, clock.now())
        vehicles.append(FlockVehicle(spec, Px4Profile(), s, fsm=VehicleFsm(state), altitude_m=10.0))
    sink = None if events is None else (lambda fv, ev: events.append((fv.spec.id, ev.kind, ev.action)))
    loop = ControlLoop(mission, net, vehicles, clock, emit=sink)
    loop.flocking = True
    return loop


def test_shared_positions_and_missing_fix():
    states = [VehicleState(1), VehicleState(2)]
    _place(states[0], (12.0, -5.0, -10.0), 0.0, velocity=(1.0, 2.0, 0.5))
    pos, vel, have = shared_positions(states, ORIGIN)
    assert pos[0] == pytest.approx([12.0, -5.0, -10.0], abs=1e-3)
    assert vel[0] == pytest.approx([1.0, 2.0, 0.5])
    assert have.tolist() == [True, False]


def test_waypoints_advance_when_the_centre_arrives_then_done_and_arrived():
    clock = _Clock()
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 4, -10), (4, 0, -10)])
    rec = loop.tick(clock.now())
    assert loop.waypoint_index == 0 and rec.target_ne_m == pytest.approx([20.0, 0.0])
    assert np.all(rec.command_ned_m_s[:, 0] > 0.0)  # everyone heads north to the waypoint
    for fv, ned in zip(loop.vehicles, [(19, 0, -10), (19, 2, -10), (21, -1, -10)], strict=True):
        _place(fv.state, ned, clock.now())
    loop.tick(clock.now())
    assert loop.waypoint_index == 1 and not loop.done
    for fv, ned in zip(loop.vehicles, [(39, 0, -10), (41, 2, -10), (40, -1, -10)], strict=True):
        _place(fv.state, ned, clock.now())
    loop.tick(clock.now())
    assert loop.done and all(fv.arrived for fv in loop.vehicles)
    assert loop.min_separation_m == pytest.approx(np.hypot(1, 1), abs=1e-3)  # (39,0)-(40,-1)


def test_stale_telemetry_is_reported_once_and_a_held_vehicle_becomes_an_obstacle():
    clock = _Clock()
    events: list[tuple[str, EventKind, str | None]] = []
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 3, -10), (3, 0, -10)], events=events)
    loop.tick(clock.now())
    clock.t += 2.0  # v3 stops reporting; the others keep going
    for fv, ned in zip(loop.vehicles[:2], [(0, 0, -10), (0, 3, -10)], strict=True):
        _place(fv.state, ned, clock.now())
    loop.tick(clock.now())
    assert events == [("v3", EventKind.TELEMETRY_STALE, "hold")]
    loop.tick(clock.now())
    assert len(events) == 1  # edge-triggered: once
    v3 = loop.vehicles[2]
    assert v3.status is State.FLOCKING  # the loop reports; only the supervisor changes states
    v3.fsm.state = State.STALE  # as the supervisor would
    rec = loop.tick(clock.now())
    assert rec.active.tolist() == [True, True, False]
    assert rec.output is not None and rec.output.neighbour_count.tolist() == [1, 1, 0]
    obstacles = loop._obstacles(rec.position_ned_m, rec.active, clock.now(), [v3.last_position_ned_m[:2]])
    assert any(np.allclose(p, [3.0, 0.0], atol=1e-3) for p in obstacles)
    # Its last position pushes v1 (3 m away, inside the avoidance range) away from it.
    assert rec.output.vectors["avoidance"][0, 0] < 0.0
    clock.t += 2.0
    loop.tick(clock.now())
    assert v3.lost and events[-1] == ("v3", EventKind.HEARTBEAT_LOST, None)
    # Heard again, and fresh for stale_after_s: recovered (each reported once).
    clock.t += 0.1
    _place(v3.state, (3, 0, -10), clock.now())
    loop.tick(clock.now())
    assert events[-1:] == [("v3", EventKind.HEARTBEAT_RECOVERED, "hold")]
    for _ in range(12):
        clock.t += 0.1
        for fv in loop.vehicles:
            _place(fv.state, fv.last_position_ned_m, clock.now())
        loop.tick(clock.now())
    assert [e[1] for e in events if e[0] == "v3"].count(EventKind.TELEMETRY_RECOVERED) == 1


def test_separation_breach_and_disarm_are_reported_on_their_edges():
    clock = _Clock()
    events: list[tuple[str, EventKind, str | None]] = []
    loop = _loop(_mission(failsafe={"min_separation_m": 2.0, "position_error_m": 0.0}), clock,
                 [(0, 0, -10), (0, 1.5, -10), (9, 0, -10)], events=events)  # fmt: skip
    loop.tick(clock.now())
    loop.tick(clock.now())
    breaches = [e[0] for e in events if e[1] is EventKind.SEPARATION_BREACH]
    assert sorted(breaches) == ["v1", "v2"]
    loop.vehicles[2].state.base_mode = 1  # v3 disarmed in the air
    loop.tick(clock.now())
    assert events[-1] == ("v3", EventKind.DISARMED, None)


def test_sensed_obstacle_ranges_become_points_in_the_shared_frame():
    clock = _Clock()
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 3, -10), (3, 0, -10)])
    s = loop.vehicles[1].state
    s.sensed = SensedRanges(np.array([np.pi / 2]), np.array([2.0]), clock.now())
    rec = loop.tick(clock.now())
    pts = loop._obstacles(rec.position_ned_m, rec.active, clock.now(), [])
    assert pts[-1] == pytest.approx([0.0, 5.0], abs=1e-3)  # 2 m east of v2 at (0, 3)


def test_geofence_stops_at_the_edge_and_reports_a_breach():
    events: list[tuple[str, EventKind, str | None]] = []
    clock = _Clock()
    mission = _mission(
        waypoints=[{"north_m": 20.0, "east_m": 0.0, "arrival_radius_m": 3.0}],
        geofence={"polygon": [[-5, -5], [21, -5], [21, 10], [-5, 10]], "ceiling_m": 20.0,
                  "action": "land"},
    )  # fmt: skip
    # v2 is alone 0.5 m short of the waypoint and 1.5 m from the fence: 3 m/s would cross it.
    loop = _loop(mission, clock, [(0, 0, -10), (19.5, 0, -10), (3, 0, -10)], events=events)
    rec = loop.tick(clock.now())
    assert rec.command_ned_m_s[1, :2] == pytest.approx([0.0, 0.0])
    assert rec.command_ned_m_s[0, 0] > 0.0  # the others still fly north
    _place(loop.vehicles[2].state, (3, 0, -25), clock.now())  # above the 20 m ceiling
    loop.tick(clock.now())
    assert events == [("v3", EventKind.FENCE_BREACH, "land")]


def test_altitude_is_held_by_the_vertical_component():
    clock = _Clock()
    loop = _loop(_mission(), clock, [(0, 0, -6), (0, 4, -10), (4, 0, -14)])
    rec = loop.tick(clock.now())
    vd = rec.command_ned_m_s[:, 2]
    assert vd[0] < 0.0 and vd[1] == pytest.approx(0.0, abs=1e-6) and vd[2] > 0.0  # climb, hold, descend
    assert np.all(np.abs(vd) <= 1.5 + 1e-9)  # max_climb_m_s


async def test_deadlines_are_absolute_so_lateness_does_not_accumulate():
    clock = _Clock(late_s=0.003)
    clock.extra = {5: 0.12}  # one stall of more than two periods
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 4, -10), (4, 0, -10)], state=State.CONNECTING)
    ticks = 0

    def stop() -> bool:
        nonlocal ticks
        ticks += 1
        return ticks > 20

    await loop.run(stop)
    j = loop.timing.jitter_s
    assert len(j) == 20
    # Every ordinary wake-up is 3 ms late against its own grid deadline, never more.
    assert all(x == pytest.approx(0.003) for k, x in enumerate(j) if k not in (5,))
    assert loop.timing.overruns == 2  # the stall skipped two whole periods, no burst
    assert loop.timing.summary()["jitter_p50_s"] == pytest.approx(0.003)


async def test_after_next_tick_returns_when_a_tick_ends_and_on_its_timeout_without_one():
    class _SlowClock(_Clock):  # ticks 20 ms apart in wall time, so a waiter can keep up
        async def sleep_until(self, deadline: float) -> None:
            await asyncio.sleep(0.02)
            await super().sleep_until(deadline)

    clock = _SlowClock()
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 4, -10), (4, 0, -10)], state=State.CONNECTING)
    seen: list[int] = []

    async def waiter() -> None:
        for _ in range(3):
            await loop.after_next_tick(5.0)
            seen.append(loop.ticks)  # woken after that tick: its count is already taken

    task = asyncio.create_task(waiter())
    await loop.run(lambda: loop.ticks >= 4)
    await asyncio.wait_for(task, 5.0)
    assert seen == [1, 2, 3]
    t0 = time.monotonic()
    await loop.after_next_tick(0.05)  # the loop is not running: the timeout ends the wait
    assert time.monotonic() - t0 >= 0.04 and not loop._after_tick


async def test_a_waiter_cancelled_as_its_tick_ends_is_cancelled_not_resumed():
    """The tick's end and a cancellation in the same loop iteration: the cancellation wins
    (asyncio.wait_for in Python 3.11 swallowed it, and a cancelled snapshot task then ran on
    forever, holding the flight's task group open at the end of the flight)."""
    loop = _loop(_mission(), _Clock(), [(0, 0, -10), (0, 4, -10), (4, 0, -10)], state=State.CONNECTING)
    for _ in range(20):
        task = asyncio.create_task(loop.after_next_tick(5.0))
        await asyncio.sleep(0)  # the task waits for the tick
        assert len(loop._after_tick) == 1
        for waiter in loop._after_tick:  # what the loop does when a tick ends
            waiter.set_result(None)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(task, 1.0)
        assert not loop._after_tick


def test_a_conflict_within_the_position_error_is_not_reported():
    """1.5 m GNSS error each: 0.3 m apart as seen may be 3.3 m apart in truth: no conflict."""
    clock = _Clock()
    events: list[tuple[str, EventKind, str | None]] = []
    mission = _mission(failsafe={"min_separation_m": 1.0, "position_error_m": 1.5})
    loop = _loop(mission, clock, [(0, 0, -10), (0, 0.3, -10), (9, 0, -10)], events=events)
    loop.tick(clock.now())
    assert not [e for e in events if e[1] is EventKind.SEPARATION_BREACH]
    # ... while the same picture with exact positions is one
    loop2 = _loop(_mission(failsafe={"min_separation_m": 1.0, "position_error_m": 0.0}), clock,
                  [(0, 0, -10), (0, 0.3, -10), (9, 0, -10)], events=events)  # fmt: skip
    loop2.tick(clock.now())
    assert sorted(e[0] for e in events if e[1] is EventKind.SEPARATION_BREACH) == ["v1", "v2"]


def test_the_reported_gnss_accuracy_keeps_noise_from_raising_a_conflict():
    """GPS_RAW_INT.h_acc 1.5 m (1 sigma) counts at 3 sigma in the check, whatever position_error_m says."""
    clock = _Clock()
    events: list[tuple[str, EventKind, str | None]] = []
    where = [(0, 0, -10), (0, 0.3, -10), (9, 0, -10)]
    mission = _mission(failsafe={"min_separation_m": 2.0, "position_error_m": 0.5})
    loop = _loop(mission, clock, where, events=events)
    loop.tick(clock.now())
    assert sorted(e[0] for e in events if e[1] is EventKind.SEPARATION_BREACH) == ["v1", "v2"]
    events.clear()
    noisy = _loop(mission, clock, where, events=events)
    for fv in noisy.vehicles:
        fv.state.gps_h_acc_m = 1.5
    noisy.tick(clock.now())
    assert not [e for e in events if e[1] is EventKind.SEPARATION_BREACH]


def test_the_guard_brakes_a_head_on_pair_and_counts_it():
    clock = _Clock()
    mission = _mission(
        waypoints=[{"north_m": 0.0, "east_m": 100.0, "arrival_radius_m": 3.0}],
        failsafe={"min_separation_m": 1.0, "position_error_m": 0.0},
    )
    # v1 flies east at 3 m/s toward v2, 3 m ahead, which flies west: the law alone keeps going.
    loop = _loop(mission, clock, [(0, 0, -10), (0, 3, -10), (40, 0, -10)])
    _place(loop.vehicles[0].state, (0, 0, -10), clock.now(), velocity=(0.0, 3.0, 0.0))
    _place(loop.vehicles[1].state, (0, 3, -10), clock.now(), velocity=(0.0, -3.0, 0.0))
    rec = loop.tick(clock.now())
    assert loop.vehicles[0].guard_interventions == 1 and loop.vehicles[1].guard_interventions == 1
    assert rec.command_ned_m_s[0, 1] < 3.0 and rec.command_ned_m_s[1, 1] > -3.0
    # closing speed of the pair no more than braking in half the gap allows
    assert rec.command_ned_m_s[0, 1] - rec.command_ned_m_s[1, 1] < 3.0
    assert loop.vehicles[2].guard_interventions == 0  # far away: untouched
