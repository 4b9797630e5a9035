"""The GCS output, wind, and determinism given a seed."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sitl_sim.config import PortsConfig
from sitl_sim.simulator import Simulator
from tests.sitl.client import MavClient, fly_up
from tests.sitl.conftest import Factory, config


async def test_gcs_port_carries_every_vehicle_and_routes_commands(make_sim: Factory) -> None:
    gcs = await MavClient(system_id=255).open()
    try:
        cfg = config(vehicles=3)
        cfg = replace(cfg, ports=PortsConfig(base_port=0, gcs_port=gcs.port))
        sim, _ = await make_sim(cfg)
        await sim.advance(1.5)
        assert {m.get_srcSystem() for m in gcs.of_type("HEARTBEAT")} == {1, 2, 3}
        assert sim.gcs_local_port is not None
        gcs.remote = ("127.0.0.1", sim.gcs_local_port)
        assert await gcs.command_ack(sim, 2, 400, 1) == 0
        assert [sim.truth(s).armed for s in (1, 2, 3)] == [False, True, False]
    finally:
        gcs.close()


async def test_wind_pushes_a_hovering_vehicle_not_a_parked_one(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=2, flavour="ardupilot", wind_ned_m_s=(2.0, 0.0, 0.0)))
    await fly_up(sim, client, 1, port=sim.vehicle_ports[0])
    drift = []
    for _ in range(50):
        await sim.advance(0.2)
        drift.append(sim.truth(1).position_ned_m[0])
    # the wind pushes it downwind at first; the velocity loop's integrator then takes the
    # steady wind out (wind_rejection_s) and the position hold brings it back
    assert 0.1 < max(drift) < 0.5  # without the integrator: over 1 m (below)
    assert drift[-1] < max(drift)
    assert sim.truth(2).position_ned_m == (0.0, 10.0, 0.0)


async def test_without_wind_rejection_the_vehicle_drifts_with_the_air(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=1, flavour="ardupilot", wind_ned_m_s=(2.0, 0.0, 0.0),
                                        wind_rejection_s=0.0))  # fmt: skip
    await fly_up(sim, client, 1, port=sim.vehicle_ports[0])
    await sim.advance(5.0)
    # the position hold alone fights it with a proportional gain: it settles downwind
    assert sim.truth(1).position_ned_m[0] > 1.0


def _trajectory(seed: int) -> np.ndarray:
    cfg = config(vehicles=3, flavour="px4", wind_gust_std_m_s=1.0, seed=seed)
    sim = Simulator(cfg, paced=False)
    out = []
    for ap in sim.autopilots:
        ap.armed = True
        sim.fleet.motors_on[ap.index] = True
        ap.takeoff_target_down = -5.0
        ap._set_behaviour(ap.profile.modes[(4 << 16) | (2 << 24)])
    for _ in range(300):
        sim.step()
        out.append(sim.positions_ned_m)
    return np.array(out)


def test_same_seed_same_flight() -> None:
    a, b, c = _trajectory(7), _trajectory(7), _trajectory(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a[-1, :, 2].max() < -4.0  # they did take off
