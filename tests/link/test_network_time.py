"""The Network's view of vehicle time over real loopback UDP: TIMESYNC both ways, dating
GLOBAL_POSITION_INT by its time_boot_ms, dropping stale and repeated samples."""

from __future__ import annotations

import asyncio
import time

import pytest

from swarmctl.link.codec import timesync_fields
from swarmctl.link.network import Network
from swarmctl.link.timesync import ARRIVAL, TIMESYNC
from tests.link.fake_vehicle import FakeVehicle, until

LAT, LON, ALT = 47.3977419, 8.5455938, 488.0


async def _vehicle(
    net: Network, system_id: int = 3, *, timesync: bool = True, up_s: float = 100.0
) -> FakeVehicle:
    t = await net.open("udpin://127.0.0.1:0")
    addr = t.local_address
    assert addr is not None
    fake = await FakeVehicle(system_id, addr).start()
    fake.answer_timesync = timesync
    fake.booted_at = time.monotonic() - up_s  # the vehicle has been up for up_s
    fake.heartbeat()
    assert await until(lambda: net.vehicle(system_id).last_heartbeat is not None)
    return fake


def _true_offset_s(net: Network, fake: FakeVehicle) -> float:
    return net.clock.now() - fake.boot_s()  # controller clock minus the vehicle's


async def test_timesync_requests_are_addressed_and_answers_give_the_offset() -> None:
    async with Network() as net:
        fake = await _vehicle(net)
        v = net.vehicles[3]
        assert await until(lambda: v.timesync.samples >= 8, 5.0)
        requests = fake.of_type("TIMESYNC")
        assert requests and all(m.tc1 == 0 for m in requests)
        assert {timesync_fields(m)[2:] for m in requests} == {(3, 1)}  # addressed to the vehicle
        ts1s = [m.ts1 for m in requests]
        assert ts1s == sorted(ts1s) and len(set(ts1s)) == len(ts1s)  # our clock, in ns
        assert v.timesync.source == TIMESYNC
        offset = v.timesync.offset_s
        assert offset is not None and offset == pytest.approx(_true_offset_s(net, fake), abs=0.003)
        assert v.rtt_s is not None and 0.0 <= v.rtt_s < 0.05
        # A stamped sample is dated by its stamp: here taken just before it was sent.
        fake.global_position(LAT, LON, ALT, time_boot_ms=round(fake.boot_s() * 1000))
        assert await until(lambda: v.global_position is not None)
        gp = v.global_position
        assert gp is not None and gp.vehicle_time_s is not None and gp.time_boot_ms is not None
        assert gp.vehicle_time_s == pytest.approx(gp.time_boot_ms / 1000.0)
        assert gp.sample_time <= gp.time and gp.latency_s < 0.01
        fake.close()


async def test_fresh_samples_of_old_measurements_are_as_old_as_their_stamps() -> None:
    # A slow link, simulated: each sample arrives 1.5 s after it was measured.
    async with Network() as net:
        fake = await _vehicle(net)
        v = net.vehicles[3]
        assert await until(lambda: v.timesync.samples >= 3, 5.0)
        fake.global_position(LAT, LON, ALT, time_boot_ms=round((fake.boot_s() - 1.5) * 1000))
        assert await until(lambda: v.global_position is not None)
        now = net.clock.now()
        gp = v.global_position
        assert gp is not None
        assert now - gp.time < 0.05  # it just arrived ...
        assert v.position_age_s(now) == pytest.approx(1.5, abs=0.02)  # ... and is 1.5 s old
        fake.close()


async def test_reordered_and_repeated_positions_are_dropped_and_a_reboot_starts_over() -> None:
    def lat(k: int) -> float:
        return LAT + k * 1e-6  # 11 cm apart: a vehicle standing still (link trust: no jumps)

    def at(k: int) -> bool:
        gp = v.global_position
        return gp is not None and abs(gp.lat_deg - lat(k)) < 2e-7  # (the fake truncates to 1e-7)

    async with Network(timesync_hz=0.0) as net:  # no TIMESYNC: the arrival fallback
        fake = await _vehicle(net, timesync=False)
        v = net.vehicles[3]
        for boot_ms, k in ((10_000, 1), (10_000, 2), (9_900, 3), (10_100, 4)):
            fake.global_position(lat(k), LON, ALT, time_boot_ms=boot_ms)
            await asyncio.sleep(0.01)
        assert await until(lambda: at(4))
        assert v.positions_dropped == 2  # the repeat of 10 000 ms and the older 9 900 ms
        gp = v.global_position
        assert gp is not None and gp.time_boot_ms == 10_100 and gp.vehicle_time_s == 10.1
        assert v.timesync.source == ARRIVAL and not fake.of_type("TIMESYNC")
        # 9.6 s back while its clock still sends: a second sender, rejected (link trust) ...
        fake.global_position(lat(5), LON, ALT, time_boot_ms=500)
        assert await until(lambda: v.rejected.get("clock_back") == 1)
        assert at(4) and v.boot_time.reboots == 0
        # ... but once the old clock has been quiet for a second, the vehicle rebooted: its
        # sample is kept and its clock offset learnt anew.
        await asyncio.sleep(1.1)
        resets = v.timesync.resets
        fake.global_position(lat(5), LON, ALT, time_boot_ms=600)
        assert await until(lambda: at(5))
        assert v.boot_time.reboots == 1 and v.timesync.resets == resets + 1
        gp = v.global_position
        assert gp is not None and gp.sample_time == gp.time  # the only sample: zero latency assumed
        # An unstamped sample (time_boot_ms 0) is taken as measured on arrival.
        fake.global_position(lat(6), LON, ALT)
        assert await until(lambda: at(6))
        gp = v.global_position
        assert gp is not None and gp.time_boot_ms is None and gp.sample_time == gp.time
        fake.close()


async def test_a_vehicles_timesync_request_is_answered_as_a_ground_station_should() -> None:
    async with Network(timesync_hz=0.0) as net:
        fake = await _vehicle(net, timesync=False)
        before = round(net.clock.now() * 1e9)
        fake.timesync(0, 777, 0, 0)  # broadcast request
        fake.timesync(0, 888, 42, 0)  # addressed to another system: not ours to answer
        assert await until(lambda: len(fake.of_type("TIMESYNC")) >= 1)
        await asyncio.sleep(0.05)
        answers = fake.of_type("TIMESYNC")
        assert len(answers) == 1
        tc1, ts1, target_system, target_component = timesync_fields(answers[0])
        assert ts1 == 777 and (target_system, target_component) == (3, 1)
        assert before <= tc1 <= round(net.clock.now() * 1e9)
        fake.close()


async def test_answers_to_someone_else_are_ignored() -> None:
    async with Network() as net:
        fake = await _vehicle(net, timesync=False)
        v = net.vehicles[3]
        assert await until(lambda: len(fake.of_type("TIMESYNC")) >= 2)
        ts1 = fake.of_type("TIMESYNC")[-1].ts1
        fake.timesync(5_000_000_000, ts1, 254, 190)  # our ts1, but addressed to another GCS
        fake.timesync(5_000_000_000, 12345, 0, 0)  # a broadcast answer to a request we never sent
        await asyncio.sleep(0.1)
        assert v.timesync.samples == 0 and v.rtt_s is None
        fake.timesync(5_000_000_000, ts1, 0, 0)  # ArduPilot-style broadcast answer to ours
        assert await until(lambda: v.timesync.samples == 1)
        fake.close()
