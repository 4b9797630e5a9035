"""Control loop units: shared frame, EKF-origin conversion, waypoints, failsafes, fence, scheduling.

No sockets: vehicle states are filled in by hand and the network has no links, so
setpoints go nowhere; what is checked is what the loop decides.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from swarmctl.control import ControlLoop, FlockVehicle, local_from_shared, shared_positions
from swarmctl.frames import GeoPoint, geodetic_from_ned
from swarmctl.link.autopilots import Px4Profile
from swarmctl.link.network import Network
from swarmctl.link.vehicle import GlobalPosition, SensedRanges, VehicleState
from swarmctl.mission import parse_mission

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


def _loop(mission, clock, positions, status="flocking", failsafes=None):
    net = Network(clock=clock)
    vehicles = []
    for spec, ned in zip(mission.vehicles, positions, strict=True):
        s = net.expect(spec.system_id)
        _place(s, ned, clock.now())
        vehicles.append(FlockVehicle(spec, Px4Profile(), s, status=status, altitude_m=10.0))
    handler = None if failsafes is None else (lambda fv, a, r: failsafes.append((fv.spec.id, a)))
    loop = ControlLoop(mission, net, vehicles, clock, on_failsafe=handler)
    loop.flocking = True
    return loop


def test_shared_positions_and_missing_fix():
    states = [VehicleState(1), VehicleState(2)]
    _place(states[0], (12.0, -5.0, -10.0), 0.0, velocity=(1.0, 2.0, 0.5))
    pos, vel, have = shared_positions(states, ORIGIN)
    assert pos[0] == pytest.approx([12.0, -5.0, -10.0], abs=1e-3)
    assert vel[0] == pytest.approx([1.0, 2.0, 0.5])
    assert have.tolist() == [True, False]


def test_position_setpoints_go_back_to_each_vehicles_own_ekf_frame():
    s = VehicleState(1)
    _place(s, (30.0, 40.0, -10.0), 0.0)
    # Its EKF origin sits at (25, 45, 0) in the shared frame: local = shared - (25, 45, 0).
    s.local_position_ned_m = (5.0, -5.0, -10.0)
    local = local_from_shared(s, np.array([50.0, 50.0, -12.0]), ORIGIN)
    assert local == pytest.approx([25.0, 5.0, -12.0], abs=1e-3)
    # GPS_GLOBAL_ORIGIN, when the vehicle sends it, wins over the estimate.
    lat, lon, alt = geodetic_from_ned(np.array([-100.0, 0.0, 0.0]), ORIGIN)
    s.ekf_origin = (float(lat), float(lon), float(alt))
    assert local_from_shared(s, np.zeros(3), ORIGIN) == pytest.approx([100.0, 0.0, 0.0], abs=1e-3)
    with pytest.raises(ValueError, match="no position"):
        local_from_shared(VehicleState(9), np.zeros(3), ORIGIN)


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


def test_stale_vehicle_is_held_excluded_and_becomes_an_obstacle():
    clock = _Clock()
    failsafes: list[tuple[str, str]] = []
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 3, -10), (3, 0, -10)], failsafes=failsafes)
    loop.tick(clock.now())
    clock.t += 2.0  # v3 stops reporting; the others keep going
    for fv, ned in zip(loop.vehicles[:2], [(0, 0, -10), (0, 3, -10)], strict=True):
        _place(fv.state, ned, clock.now())
    rec = loop.tick(clock.now())
    v3 = loop.vehicles[2]
    assert v3.status == "stale" and failsafes == [("v3", "hold")]
    assert rec.active.tolist() == [True, True, False]
    assert rec.output is not None and rec.output.neighbour_count.tolist() == [1, 1, 0]
    obstacles = loop._obstacles(rec.position_ned_m, rec.active, clock.now(), [v3.last_position_ned_m[:2]])
    assert any(np.allclose(p, [3.0, 0.0], atol=1e-3) for p in obstacles)
    # Its last position pushes v1 (3 m away, inside the avoidance range) away from it.
    assert rec.output.vectors["avoidance"][0, 0] < 0.0
    clock.t += 2.0
    loop.tick(clock.now())
    assert v3.lost and any("v3: lost" in p for p in loop.network.problems)


def test_sensed_obstacle_ranges_become_points_in_the_shared_frame():
    clock = _Clock()
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 3, -10), (3, 0, -10)])
    s = loop.vehicles[1].state
    s.sensed = SensedRanges(np.array([np.pi / 2]), np.array([2.0]), clock.now())
    rec = loop.tick(clock.now())
    pts = loop._obstacles(rec.position_ned_m, rec.active, clock.now(), [])
    assert pts[-1] == pytest.approx([0.0, 5.0], abs=1e-3)  # 2 m east of v2 at (0, 3)


def test_geofence_stops_at_the_edge_and_acts_on_a_breach():
    failsafes: list[tuple[str, str]] = []
    clock = _Clock()
    mission = _mission(
        waypoints=[{"north_m": 20.0, "east_m": 0.0, "arrival_radius_m": 3.0}],
        geofence={"polygon": [[-5, -5], [21, -5], [21, 10], [-5, 10]], "ceiling_m": 20.0,
                  "action": "land"},
    )  # fmt: skip
    # v2 is alone 0.5 m short of the waypoint and 1.5 m from the fence: 3 m/s would cross it.
    loop = _loop(mission, clock, [(0, 0, -10), (19.5, 0, -10), (3, 0, -10)], failsafes=failsafes)
    rec = loop.tick(clock.now())
    assert rec.command_ned_m_s[1, :2] == pytest.approx([0.0, 0.0])
    assert rec.command_ned_m_s[0, 0] > 0.0  # the others still fly north
    _place(loop.vehicles[2].state, (3, 0, -25), clock.now())  # above the 20 m ceiling
    loop.tick(clock.now())
    assert loop.vehicles[2].status == "fenced" and failsafes == [("v3", "land")]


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
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 4, -10), (4, 0, -10)], status="waiting")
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
