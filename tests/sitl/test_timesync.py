"""TIMESYNC in the SITL, and telemetry age through a slow, jittery link.

Unpaced: each flavour answers a request as its autopilot does (PX4 addressed to the
requester, ArduPilot broadcast), from the boot clock that time_boot_ms stamps.
Paced, over loopback UDP with the controller's Network: with a link fault of
200 ms one way and 100 ms jitter, the measured age of each sample on arrival is
the one-way delay (200-300 ms) although by arrival time it would be 0, the round
trip is about twice the latency, and samples that jitter reordered are dropped.
"""

from __future__ import annotations

import asyncio
import socket
import statistics
from typing import Literal

import pytest

from sitl_sim.config import FaultConfig, PortsConfig, SimConfig, VehicleConfig
from sitl_sim.simulator import Simulator
from swarmctl.link.clock import ScaledClock
from swarmctl.link.codec import Encoder, timesync_fields
from swarmctl.link.network import Network
from swarmctl.link.timesync import TIMESYNC
from tests.sitl.conftest import Factory, config

pytestmark = pytest.mark.timeout(60)
Flavour = Literal["px4", "ardupilot"]


def _request(ts1: int, target_system: int = 0, target_component: int = 0) -> bytes:
    return Encoder(255, 190).timesync(0, ts1, target_system, target_component)


@pytest.mark.parametrize(("flavour", "targets"), [("px4", (255, 190)), ("ardupilot", (0, 0))])
async def test_a_request_is_answered_with_the_boot_clock_in_ns(
    make_sim: Factory, flavour: str, targets: tuple[int, int]
) -> None:
    sim, client = await make_sim(config(flavour=flavour))
    await sim.advance(1.0)
    client.send_raw(_request(123_456_789, 1, 1))
    await sim.advance(0.1)
    answers = client.of_type("TIMESYNC", 1)
    assert len(answers) == 1
    tc1, ts1, target_system, target_component = timesync_fields(answers[0])
    assert ts1 == 123_456_789 and (target_system, target_component) == targets
    # tc1 is the clock time_boot_ms counts: the sim time when the request was handled
    # (unpaced, the step time; the next position stamp is one step later).
    stamps = [m.time_boot_ms for m in client.of_type("GLOBAL_POSITION_INT", 1)]
    assert stamps[-1] - 200 <= tc1 / 1e6 <= stamps[-1]


async def test_requests_for_another_system_and_answers_are_not_answered(make_sim: Factory) -> None:
    sim, client = await make_sim(config(vehicles=3), shared=True)
    client.send_raw(_request(1, 2, 1))  # vehicle 2 only
    client.send_raw(_request(2, 0, 0))  # everyone on the link
    client.send_raw(Encoder(255, 190).timesync(5_000, 3, 0, 0))  # an answer: nothing to say
    await sim.advance(0.2)
    answered = sorted((m.get_srcSystem(), m.ts1) for m in client.of_type("TIMESYNC"))
    assert answered == [(1, 2), (2, 1), (2, 2), (3, 2)]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def _watch(net: Network, seconds: float, dt_s: float = 0.005) -> list[tuple[float, float, float]]:
    """(arrival, measured, vehicle time) of every new sample of vehicle 1 the Network keeps."""
    out: list[tuple[float, float, float]] = []
    last = None
    for _ in range(round(seconds / dt_s)):
        gp = net.vehicle(1).global_position
        if gp is not None and gp is not last and gp.vehicle_time_s is not None:
            out.append((gp.time, gp.sample_time, gp.vehicle_time_s))
            last = gp
        await asyncio.sleep(dt_s)
    return out


@pytest.mark.parametrize(("flavour", "shared"), [("px4", False), ("ardupilot", True)])
async def test_age_through_a_slow_jittery_link_is_the_latency(flavour: Flavour, shared: bool) -> None:
    latency_s, jitter_s = 0.2, 0.1  # one way: 200 ms + uniform(0, 100 ms), both directions
    port = _free_port()
    ports = PortsConfig(base_port=0, shared_port=port) if shared else PortsConfig(base_port=port)
    cfg = SimConfig(
        vehicles=(VehicleConfig(1, flavour),), ports=ports, position_rate_hz=20.0,
        faults=(FaultConfig("link", vehicle=1, latency_ms=1000 * latency_s, jitter_ms=1000 * jitter_s),),
    )  # fmt: skip
    async with Network(clock=ScaledClock(1.0), timesync_hz=10.0) as net:  # a full window soon
        await net.open(f"udpin://127.0.0.1:{port}")
        async with Simulator(cfg):
            v = net.vehicle(1)
            assert await net.wait_for(lambda: v.timesync.samples >= 16, 10.0)
            kept = await _watch(net, 2.0)
        ts = v.timesync
        assert ts.source == TIMESYNC
        best, rtt = ts.best_rtt_s, ts.rtt_s
        assert best is not None and rtt is not None
        # Round trip: twice 200 ms plus two jitters in [0, 100 ms] (and a little scheduling);
        # the best of 16 is below the mean round trip (500 ms) but for odds of 2^-16.
        assert 2 * latency_s <= best < 2 * latency_s + jitter_s
        assert 2 * latency_s <= rtt <= 2 * (latency_s + jitter_s) + 0.03
        # Age on arrival = the one-way delay of that sample, in [200, 300] ms. The offset rests
        # on the fastest exchange, whose two legs differ by at most (best - 400 ms); that,
        # halved, bounds the error, plus 15 ms for the event loops on both sides.
        slack = (best - 2 * latency_s) / 2 + 0.015
        ages = [arrival - measured for arrival, measured, _ in kept]
        assert len(ages) > 25
        assert min(ages) >= latency_s - slack
        assert max(ages) <= latency_s + jitter_s + slack
        assert abs(statistics.median(ages) - (latency_s + jitter_s / 2)) < 0.03 + slack
        # By arrival time every one of them would have been 0 s old.
        # 20 Hz samples with 100 ms of jitter overtake each other: the stale ones were dropped.
        assert v.positions_dropped > 0
        stamps = [vt for _, _, vt in kept]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


async def test_a_link_slower_than_the_stale_threshold_makes_old_samples() -> None:
    # 1.5 s one way, stale_after_s is typically 1 s: every sample is fresh on arrival and too old.
    speedup = 4.0
    port = _free_port()
    cfg = SimConfig(
        vehicles=(VehicleConfig(1, "px4"),), ports=PortsConfig(base_port=port), speedup=speedup,
        faults=(FaultConfig("link", vehicle=1, latency_ms=1500.0),),
    )  # fmt: skip
    async with Network(clock=ScaledClock(speedup)) as net:
        await net.open(f"udpin://127.0.0.1:{port}")
        async with Simulator(cfg):
            v = net.vehicle(1)
            assert await net.wait_for(lambda: v.timesync.samples >= 2, 20.0)
            kept = await _watch(net, 1.0)  # wall s: 4 s of sim time
        rtt = v.rtt_s
        assert rtt is not None and rtt == pytest.approx(3.0, abs=0.1)
        ages = [arrival - measured for arrival, measured, _ in kept]
        assert ages and all(age == pytest.approx(1.5, abs=0.1) for age in ages)
