"""Setpoint handling: addressing, type_mask, frames, global setpoints, per-vehicle origins."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.config import PortsConfig, SimConfig, VehicleConfig
from tests.sitl.client import fly_up, stream_velocity
from tests.sitl.conftest import Factory


async def _guided(sim, client, target: int = 1, port: int | None = None) -> None:
    await fly_up(sim, client, target, port=port)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
async def test_setpoints_for_another_system_are_ignored_broadcast_ones_taken(
    make_sim: Factory, flavour: str
) -> None:
    # PX4 mavlink_receiver.cpp and ArduPilot MAVLink_routing::check_and_forward: a setpoint is
    # for this vehicle when target_system is its own or 0 (broadcast), likewise the component.
    sim, client = await make_sim(flavour=flavour, vehicles=2)
    port1 = sim.vehicle_ports[0]
    await _guided(sim, client, 1, port1)
    if flavour == "px4":
        await stream_velocity(sim, client, 1, (0.0, 0.0, 0.0), 0.3, port=port1)
        assert await client.command_ack(sim, 1, 176, 1, 6, 0, port=port1) == 0  # OFFBOARD
    before = sim.truth(1).position_ned_m
    for _ in range(20):  # on vehicle 1's own link, but addressed to system 2
        client.velocity(2, 3.0, 0.0, 0.0, port=port1)
        client.velocity(1, 0.0, 0.0, 0.0, port=port1)  # (PX4 keeps its offboard signal)
        await sim.advance(0.1)
    after = sim.truth(1).position_ned_m
    assert np.linalg.norm(np.subtract(after, before)) < 0.2
    await stream_velocity(sim, client, 0, (3.0, 0.0, 0.0), 2.0, port=port1)  # broadcast
    assert sim.truth(1).position_ned_m[0] - after[0] > 3.0


async def test_type_mask_position_and_velocity(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await _guided(sim, client)
    for _ in range(150):
        client.position(1, 10.0, -5.0, -8.0)
        await sim.advance(0.1)
    p = sim.truth(1).position_ned_m
    assert np.allclose(p, (10.0, -5.0, -8.0), atol=0.3)
    # velocity-only mask with position fields full of garbage: position is ignored
    for _ in range(20):
        client.send(
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x0DC7, 1e9, 1e9, 1e9, 0.0, 2.0, 0.0, 0, 0, 0, 0, 0
            )
        )
        await sim.advance(0.1)
    v = sim.truth(1).velocity_ned_m_s
    assert abs(v[1] - 2.0) < 0.2 and abs(v[0]) < 0.2


async def test_body_frame_velocity_follows_yaw(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await _guided(sim, client)
    # yaw to east (90 deg) with a position-hold setpoint that uses yaw
    client.send(
        mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0x09C7, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, math.pi / 2, 0
        )
    )
    await sim.advance(1.0)  # ArduPilot turns at most ATC_SLEW_YAW = 60 deg/s: 90 deg take 1.5 s
    assert 45.0 < math.degrees(sim.fleet.yaw_rad[0]) < 75.0
    await sim.advance(1.0)
    assert abs(math.degrees(sim.fleet.yaw_rad[0]) - 90.0) < 0.1
    for _ in range(20):
        client.velocity(1, 2.0, 0.0, 0.0, frame=mavlink.MAV_FRAME_BODY_NED)
        await sim.advance(0.1)
    v = sim.truth(1).velocity_ned_m_s
    assert v[1] > 1.8 and abs(v[0]) < 0.2  # forward = east


async def test_global_int_setpoint(make_sim: Factory) -> None:
    sim, client = await make_sim(flavour="ardupilot")
    await _guided(sim, client)
    lat, lon, _ = sim.origins.geodetic(np.array([20.0, 10.0, 0.0]))
    for _ in range(200):
        client.send(
            mavlink.MAVLink_set_position_target_global_int_message(
                0,
                1,
                1,
                mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                0x0DF8,
                round(float(lat) * 1e7),
                round(float(lon) * 1e7),
                6.0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )
        await sim.advance(0.1)
    p = sim.truth(1).position_ned_m
    assert np.allclose(p, (20.0, 10.0, -6.0), atol=0.3)


async def test_local_position_is_relative_to_each_vehicles_origin(make_sim: Factory) -> None:
    cfg = SimConfig(
        vehicles=(
            VehicleConfig(1, "px4", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
            VehicleConfig(2, "px4", (5.0, 5.0, 0.0), (105.0, -45.0, 0.0)),
        ),
        ports=PortsConfig(base_port=0),
    )
    sim, client = await make_sim(cfg)
    await sim.advance(1.0)
    lp1 = client.last("LOCAL_POSITION_NED", 1)
    lp2 = client.last("LOCAL_POSITION_NED", 2)
    assert abs(lp1.x) < 1e-3 and abs(lp1.y) < 1e-3
    # vehicle 2 sits at world (5, 5) while its EKF origin is at world (105, -45)
    assert abs(lp2.x - (5.0 - 105.0)) < 0.01 and abs(lp2.y - (5.0 + 45.0)) < 0.01
    assert await client.command_ack(sim, 1, 512, 49, port=sim.vehicle_ports[0]) == 0
    assert await client.command_ack(sim, 2, 512, 49, port=sim.vehicle_ports[1]) == 0
    await sim.advance(0.1)
    o1 = client.last("GPS_GLOBAL_ORIGIN", 1)
    o2 = client.last("GPS_GLOBAL_ORIGIN", 2)
    assert o1 is not None and o2 is not None and o1.latitude != o2.latitude
    g2 = client.last("GLOBAL_POSITION_INT", 2)
    lat, lon, _ = sim.origins.geodetic(np.array([5.0, 5.0, 0.0]))
    assert abs(g2.lat - float(lat) * 1e7) <= 1 and abs(g2.lon - float(lon) * 1e7) <= 1
    # a LOCAL_NED position setpoint is in the vehicle's own frame
    await fly_up(sim, client, 2, port=sim.vehicle_ports[1])
    for _ in range(20):
        client.velocity(2, 0.0, 0.0, 0.0, port=sim.vehicle_ports[1])
        await sim.advance(0.1)
    assert await client.command_ack(sim, 2, 176, 129, 6, 0, port=sim.vehicle_ports[1]) == 0
    for _ in range(150):
        client.position(2, -95.0, 40.0, -5.0, port=sim.vehicle_ports[1])
        await sim.advance(0.1)
    assert np.allclose(sim.truth(2).position_ned_m, (10.0, -5.0, -5.0), atol=0.3)
