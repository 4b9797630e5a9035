"""The world: collisions crash vehicles (and they stay down), OBSTACLE_DISTANCE sees a known layout."""

from __future__ import annotations

import numpy as np

from swarmctl.obstacles import parse_obstacles
from tests.sitl.client import fly_up, stream_velocity
from tests.sitl.conftest import Factory, config


async def test_two_vehicles_colliding_both_crash_and_stay_down(make_sim: Factory) -> None:
    sim, client = await make_sim(
        config(vehicles=2, flavour="ardupilot", starts=[(0.0, 0.0, 0.0), (0.0, 12.0, 0.0)])
    )
    p1, p2 = sim.vehicle_ports
    seen: list[object] = []
    sim.crash_listeners.append(seen.append)
    await fly_up(sim, client, 1, port=p1)
    await fly_up(sim, client, 2, port=p2)
    for _ in range(60):
        client.velocity(1, 0.0, 3.0, 0.0, port=p1)
        client.velocity(2, 0.0, -3.0, 0.0, port=p2)
        await sim.advance(0.1)
    assert sim.crashed.tolist() == [True, True]
    causes = sorted((e.system_id, e.cause) for e in sim.events)
    assert causes == [(1, "vehicle 2"), (2, "vehicle 1")]
    assert len(seen) == 2
    await sim.advance(1.5)
    for sid in (1, 2):
        t = sim.truth(sid)
        assert t.crashed and not t.armed and t.position_ned_m[2] == 0.0
        assert client.last("HEARTBEAT", sid).system_status == 6  # EMERGENCY
        assert any("Crashed" in m.text for m in client.of_type("STATUSTEXT", sid))
    # stays down: arming is denied, setpoints do nothing
    assert await client.command_ack(sim, 1, 400, 1, port=p1) == 2
    before = sim.truth(1).position_ned_m
    await stream_velocity(sim, client, 1, (0.0, 3.0, -2.0), 1.0, port=p1)
    assert sim.truth(1).position_ned_m == before


async def test_vehicles_at_different_altitudes_do_not_collide(make_sim: Factory) -> None:
    sim, client = await make_sim(
        config(vehicles=2, flavour="ardupilot", starts=[(0.0, 0.0, 0.0), (0.0, 12.0, 0.0)])
    )
    p1, p2 = sim.vehicle_ports
    await fly_up(sim, client, 1, port=p1, alt_m=4.0)
    await fly_up(sim, client, 2, port=p2, alt_m=9.0)
    for _ in range(60):
        client.velocity(1, 0.0, 3.0, 0.0, port=p1)
        client.velocity(2, 0.0, -3.0, 0.0, port=p2)
        await sim.advance(0.1)
    assert not sim.crashed.any()
    assert sim.truth(1).position_ned_m[1] > 12.0  # they passed each other


async def test_flying_into_an_obstacle_crashes(make_sim: Factory) -> None:
    obstacles = tuple(parse_obstacles([{"type": "box", "center": [20.0, 0.0], "size": [4.0, 10.0]}]))
    sim, client = await make_sim(config(flavour="ardupilot", obstacles=obstacles))
    await fly_up(sim, client, 1)
    await stream_velocity(sim, client, 1, (3.0, 0.0, 0.0), 8.0)
    assert sim.crashed[0]
    event = sim.events[0]
    assert event.cause == "obstacle"
    # collision distance 1 m before the box face at north 18
    assert 16.5 < event.position_ned_m[0] < 18.0


async def test_obstacle_distance_against_a_known_layout(make_sim: Factory) -> None:
    # a box face 10 m north, a circle 10 m east (surface at 8 m), a point 15 m south
    obstacles = tuple(
        parse_obstacles(
            [
                {"type": "box", "center": [12.0, 0.0], "size": [4.0, 6.0]},
                {"type": "circle", "center": [0.0, 10.0], "radius": 2.0},
                {"type": "points", "points": [[-15.0, 0.0]]},
            ]
        )
    )
    sim, client = await make_sim(config(flavour="px4", obstacles=obstacles, range_sensor_max_m=20.0))
    await sim.advance(1.0)
    od = client.last("OBSTACLE_DISTANCE", 1)
    assert od is not None
    assert od.increment == 5 and od.frame == 1 and od.max_distance == 2000
    d = np.array(od.distances)
    assert len(d) == 72
    assert abs(d[0] - 1000) <= 1  # north: box face at 10 m
    assert abs(d[18] - 800) <= 1  # east (90 deg): circle surface at 8 m
    assert abs(d[36] - 1500) <= 1  # south (180 deg): the point at 15 m
    assert d[54] == 2001  # west: nothing within range -> max_distance + 1
    # a box face 3 m wide at 10 m: sectors at +/-15 deg see it (10/cos 15 = 10.35 m)
    assert abs(d[3] - 1035) <= 2 and abs(d[69] - 1035) <= 2
    assert d[6] == 2001  # 30 deg: misses the box (tan 30 * 10 = 5.8 m > 3)
