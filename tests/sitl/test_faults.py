"""Injected faults: a silent link, motor failure, packet loss, GPS noise."""

from __future__ import annotations

import asyncio

import numpy as np

from sitl_sim.config import FaultConfig
from tests.sitl.client import fly_up
from tests.sitl.conftest import Factory, config


async def test_link_goes_silent_at_the_configured_time(make_sim: Factory) -> None:
    cfg = config(vehicles=2, faults=(FaultConfig("link_silent", vehicle=2, at_s=2.0),))
    sim, client = await make_sim(cfg)
    await sim.advance(1.0)
    assert client.of_type("HEARTBEAT", 2)
    await sim.advance(1.5)
    n2, n1 = len(client.of_type("LOCAL_POSITION_NED", 2)), len(client.of_type("LOCAL_POSITION_NED", 1))
    await sim.advance(2.0)
    assert len(client.of_type("LOCAL_POSITION_NED", 2)) == n2
    assert len(client.of_type("LOCAL_POSITION_NED", 1)) > n1 + 15
    # and it no longer hears commands
    client.command(2, 400, 1, port=sim.vehicle_ports[1])
    await sim.advance(0.5)
    assert not sim.truth(2).armed


async def test_motor_failure_in_flight_falls_and_crashes(make_sim: Factory) -> None:
    sim, client = await make_sim(config(flavour="ardupilot"))
    await fly_up(sim, client, 1, alt_m=8.0)
    sim.fail_motors(1)
    assert await sim.wait_until(lambda: sim.truth(1).crashed, 10.0)
    assert sim.events[-1].cause == "ground"
    await sim.advance(1.2)
    assert client.last("HEARTBEAT", 1).system_status == 6
    assert not client.last("SYS_STATUS", 1).onboard_control_sensors_health & 0x10000000


async def test_packet_loss_drops_about_that_fraction(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=2, position_rate_hz=50.0))
    sim.set_link_fault(2, loss_fraction=0.5)
    start1, start2 = (
        len(client.of_type("LOCAL_POSITION_NED", 1)),
        len(client.of_type("LOCAL_POSITION_NED", 2)),
    )
    await sim.advance(10.0)
    got1 = len(client.of_type("LOCAL_POSITION_NED", 1)) - start1
    got2 = len(client.of_type("LOCAL_POSITION_NED", 2)) - start2
    assert got1 >= 495
    assert 0.35 * got1 < got2 < 0.65 * got1


async def test_gps_noise_shows_in_reports_not_in_truth(make_sim: Factory) -> None:
    cfg = config(position_rate_hz=50.0, faults=(FaultConfig("gps_noise", vehicle=1, std_m=0.5),))
    sim, client = await make_sim(cfg)
    start = len(client.of_type("LOCAL_POSITION_NED", 1))
    await sim.advance(4.0)
    xs = np.array([m.x for m in client.of_type("LOCAL_POSITION_NED", 1)[start:]])
    assert len(xs) > 150
    assert 0.35 < xs.std() < 0.65
    assert sim.truth(1).position_ned_m == (0.0, 0.0, 0.0)


async def test_latency_holds_traffic_back(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=1))
    # 1 s each way (wall time scaled by 1/speedup; unpaced sims use speedup 1)
    sim.set_link_fault(1, latency_ms=1000.0)
    client.command(1, 400, 1)
    await sim.advance(0.2)
    assert not sim.truth(1).armed  # still in flight to the vehicle
    await asyncio.sleep(1.2)
    await sim.advance(0.1)
    assert sim.truth(1).armed
    assert not [m for m in client.of_type("COMMAND_ACK") if m.command == 400]  # ack on its way back
    await asyncio.sleep(1.2)
    await sim.advance(0.1)
    assert [m.result for m in client.of_type("COMMAND_ACK") if m.command == 400] == [0]


async def test_time_correlated_gps_noise_has_its_std_and_correlation_time(make_sim: Factory) -> None:
    """First-order Gauss-Markov: stationary std, autocorrelation exp(-lag / tau), per axis."""
    sim, _client = await make_sim(config(vehicles=50))
    sim.set_gps_noise(None, 1.5, correlation_s=2.0)
    dt = 0.1
    errors = np.array([sim.advance_gps_error(k * dt).copy() for k in range(2000)])  # (T, 50, 3)
    samples = errors.reshape(len(errors), -1)
    assert abs(float(np.std(samples)) - 1.5) < 0.1
    for lag_s in (0.5, 2.0, 4.0):
        k = round(lag_s / dt)
        r = np.mean(samples[:-k] * samples[k:]) / np.mean(samples * samples)
        assert abs(r - np.exp(-lag_s / 2.0)) < 0.06, (lag_s, r)
    # correlation_s 0 keeps the white noise of before: no correlation from one sample to the next
    sim.set_gps_noise(None, 1.5)
    white = np.array([sim.advance_gps_error(200.0 + k * dt).copy() for k in range(400)]).reshape(400, -1)
    assert abs(np.mean(white[:-1] * white[1:]) / np.mean(white * white)) < 0.05


async def test_correlated_gps_noise_shows_in_the_reported_velocity_too(make_sim: Factory) -> None:
    # The reported velocity carries the error's mean drift back (-e / tau): a hovering vehicle's
    # reported position and velocity move together, as a navigation filter's do.
    sim, client = await make_sim(config(vehicles=1, position_rate_hz=10.0))
    sim.set_gps_noise(None, 2.0, correlation_s=4.0)
    before = len(client.messages)
    await sim.advance(20.0)
    lpn = [m for m in client.messages[before:] if m.get_type() == "LOCAL_POSITION_NED"]
    x = np.array([m.x for m in lpn])
    vx = np.array([m.vx for m in lpn])
    assert 0.2 < float(np.std(vx)) < 1.0  # about 2 m / 4 s
    assert np.corrcoef(x - x.mean(), vx)[0, 1] < -0.9  # velocity error = -(position error) / tau
    sim.set_gps_noise(None, 2.0)  # white: the velocity stays clean
    before = len(client.messages)
    await sim.advance(5.0)
    assert max(abs(m.vx) for m in client.messages[before:] if m.get_type() == "LOCAL_POSITION_NED") < 1e-6
