"""Component tests: the Network against pymavlink peers over real loopback UDP (and TCP)."""

from __future__ import annotations

import asyncio
import os
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.errors import LinkError
from swarmctl.link.clock import ScaledClock
from swarmctl.link.network import VELOCITY_TYPE_MASK, Network
from swarmctl.link.vehicle import LinkStats
from swarmctl.urls import UrlError, parse_url
from tests.link.fake_vehicle import FakeVehicle, until
from tests.system.harness import free_port_block


async def _listen(net: Network) -> tuple[str, int]:
    t = await net.open("udpin://127.0.0.1:0")
    addr = t.local_address
    assert addr is not None
    return addr


async def test_heartbeat_and_position_reach_vehicle_state_and_gcs_heartbeat_returns():
    async with Network(heartbeat_hz=20.0) as net:
        addr = await _listen(net)
        fake = await FakeVehicle(3, addr).start()
        fake.custom_mode = 0x00060000
        fake.base_mode |= 128
        fake.heartbeat()
        fake.global_position(47.3977419, 8.5455938, 488.0)
        assert await until(lambda: 3 in net.vehicles and net.vehicles[3].global_position is not None)
        v = net.vehicles[3]
        assert v.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert v.armed and v.custom_mode == 0x00060000
        gp = v.global_position
        assert gp is not None
        assert gp.lat_deg == pytest.approx(47.3977419, abs=1e-7)
        assert gp.alt_amsl_m == pytest.approx(488.0)
        assert gp.velocity_ned_m_s == pytest.approx((1.0, -2.0, 0.0))
        assert gp.heading_deg == pytest.approx(90.0)
        # The network answers whoever spoke with a GCS heartbeat.
        assert await until(lambda: len(fake.of_type("HEARTBEAT")) >= 2)
        hb = fake.of_type("HEARTBEAT")[0]
        assert hb.type == mavlink.MAV_TYPE_GCS and hb.get_srcSystem() == 255
        fake.close()


async def test_a_heartbeat_round_over_many_links_reaches_every_vehicle_between_loop_turns():
    """40 vehicles on links of their own: each gets the GCS heartbeat, and a round yields
    to the event loop every 16 links (a control tick due mid-round is not held up by it)."""
    async with Network(heartbeat_hz=10.0) as net:
        base = free_port_block(40)
        fakes = []
        for k in range(40):
            await net.open(f"udpin://127.0.0.1:{base + k}")
            fakes.append(await FakeVehicle(k + 1, ("127.0.0.1", base + k)).start())
        for fake in fakes:
            fake.heartbeat()
        assert await until(lambda: len(net.vehicles) == 40)
        events: list[str] = []
        sent = net._send_heartbeat_on

        def spy(transport: Any, peers: Any = None) -> None:
            events.append("heartbeat")
            sent(transport, peers)

        net._send_heartbeat_on = spy  # type: ignore[method-assign]
        loop = asyncio.get_running_loop()
        turning = [True]

        def turn() -> None:  # one entry per turn of the event loop
            events.append("turn")
            if turning[0]:
                loop.call_soon(turn)

        heard = [len(f.of_type("HEARTBEAT")) for f in fakes]
        loop.call_soon(turn)
        try:
            assert await until(
                lambda: all(len(f.of_type("HEARTBEAT")) >= h + 2 for f, h in zip(fakes, heard, strict=True)))
        finally:
            turning[0] = False
        runs = [len(r) for r in "".join("h" if e == "heartbeat" else " " for e in events).split()]
        assert sum(runs) >= 80 and max(runs) <= 16, runs
        for fake in fakes:
            fake.close()


async def test_command_ack_is_matched_and_silence_is_retried_with_confirmation_incremented():
    dropped: list[int] = []

    def drop_first(msg):
        if not dropped:
            dropped.append(msg.confirmation)
            return None
        return mavlink.MAV_RESULT_ACCEPTED

    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr, ack_policy=drop_first).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s=0.2)
        assert res.accepted and res.attempts == 2
        assert [c.confirmation for c in fake.commands] == [0, 1]
        assert fake.commands[0].param1 == 1.0
        fake.close()


async def test_no_ack_at_all_gives_a_result_not_an_exception():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr, ack_policy=lambda m: None).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(1, mavlink.MAV_CMD_NAV_LAND, timeout_s=0.05, retries=2)
        assert res.result is None and res.attempts == 3
        assert "no COMMAND_ACK" in res.describe()
        fake.close()


async def test_denied_command_reports_the_result():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(
            1, addr, ack_policy=lambda m: mavlink.MAV_RESULT_DENIED
        ).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(1, mavlink.MAV_CMD_DO_SET_MODE, (1, 6), timeout_s=0.5)
        assert not res.accepted and res.describe() == "MAV_RESULT_DENIED"
        fake.close()


def _later_ack(fake: FakeVehicle, msg: Any, delays_s: list[float], results: list[int]) -> None:
    """After answering ``msg`` IN_PROGRESS, send further acks for it ``delays_s`` later (real time)."""
    loop = asyncio.get_running_loop()
    for delay, result in zip(delays_s, results, strict=True):
        ack = mavlink.MAVLink_command_ack_message(
            msg.command, result, 50, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        loop.call_later(delay, fake.send, ack)


async def test_in_progress_waits_for_the_final_ack_without_resending():
    fake: FakeVehicle

    def working(msg: Any) -> int:
        # Progress at 0.15 s and 0.3 s, the final ACCEPTED at 0.45 s: all past the 0.1 s ack timeout.
        _later_ack(fake, msg, [0.15, 0.3, 0.45], [mavlink.MAV_RESULT_IN_PROGRESS] * 2 + [0])
        return int(mavlink.MAV_RESULT_IN_PROGRESS)

    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr, ack_policy=working).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(
            1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1, retries=3, in_progress_timeout_s=2.0
        )
        assert res.accepted and res.attempts == 1
        assert [c.confirmation for c in fake.commands] == [0]  # no resend while in progress
        assert net.unexpected_acks == 0
        fake.close()


async def test_in_progress_then_failed_reports_the_final_result():
    fake: FakeVehicle

    def working(msg: Any) -> int:
        _later_ack(fake, msg, [0.2], [mavlink.MAV_RESULT_FAILED])
        return int(mavlink.MAV_RESULT_IN_PROGRESS)

    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr, ack_policy=working).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1, retries=3)
        assert res.result == mavlink.MAV_RESULT_FAILED and res.attempts == 1
        assert len(fake.commands) == 1
        fake.close()


async def test_in_progress_without_a_final_ack_is_bounded_and_says_in_progress():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(
            1, addr, ack_policy=lambda m: mavlink.MAV_RESULT_IN_PROGRESS
        ).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        res = await net.command_long(
            1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1, retries=3, in_progress_timeout_s=0.4
        )
        elapsed = loop.time() - t0
        assert res.in_progress and not res.accepted
        assert res.result == mavlink.MAV_RESULT_IN_PROGRESS and res.attempts == 1
        assert "IN_PROGRESS" in res.describe()
        assert len(fake.commands) == 1
        assert 0.35 <= elapsed < 1.0  # the in-progress wait, not 4 x 0.1 s of resends nor forever
        # The default bound is 3 x timeout_s.
        t0 = loop.time()
        res = await net.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1, retries=0)
        assert res.in_progress and 0.25 <= loop.time() - t0 < 0.8
        fake.close()


async def test_in_progress_after_a_lost_first_copy_stops_the_resends():
    fake: FakeVehicle
    seen: list[int] = []

    def drop_first_then_work(msg: Any) -> int | None:
        seen.append(msg.confirmation)
        if len(seen) == 1:
            return None
        _later_ack(fake, msg, [0.25], [0])
        return int(mavlink.MAV_RESULT_IN_PROGRESS)

    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr, ack_policy=drop_first_then_work).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        res = await net.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=0.1, retries=5)
        assert res.accepted and res.attempts == 2
        assert seen == [0, 1]
        fake.close()


async def test_scaled_clock_scales_the_in_progress_wait():
    async with Network(clock=ScaledClock(10.0)) as net:
        addr = await _listen(net)
        fake = await FakeVehicle(
            1, addr, ack_policy=lambda m: mavlink.MAV_RESULT_IN_PROGRESS
        ).start()
        fake.heartbeat()
        assert await until(lambda: 1 in net.vehicles)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        # 3 s of controller time at 10x: 0.3 s of wall time.
        res = await net.command_long(
            1, mavlink.MAV_CMD_NAV_TAKEOFF, timeout_s=1.0, retries=1, in_progress_timeout_s=3.0
        )
        assert res.in_progress and 0.25 <= loop.time() - t0 < 0.8
        fake.close()


async def test_unexpected_ack_and_malformed_bytes_are_counted_not_fatal():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(2, addr).start()
        fake.heartbeat()
        assert await until(lambda: 2 in net.vehicles)
        fake.send(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190))
        fake.send_raw(os.urandom(40))
        fake.send_raw(b"\xfd\x09\x00\x00\x00\x02\x01\x00\x00\x00garbage-crc")
        good = fake.mav.heartbeat_encode(2, 12, 0, 0, 3, 3).pack(fake.mav)
        fake.send_raw(good[:-3])  # torn packet
        fake.global_position(1.0, 2.0, 3.0)
        assert await until(lambda: net.vehicles[2].global_position is not None)
        assert net.unexpected_acks == 1
        assert net.bad_packets >= 1
        # Still alive: a command round-trips.
        res = await net.command_long(2, mavlink.MAV_CMD_NAV_LAND, timeout_s=0.5)
        assert res.accepted
        fake.close()


async def test_duplicate_system_id_from_two_sources_is_reported():
    async with Network() as net:
        addr = await _listen(net)
        a = await FakeVehicle(5, addr).start()
        b = await FakeVehicle(5, addr).start()
        a.heartbeat()
        assert await until(lambda: 5 in net.vehicles and net.vehicles[5].last_heartbeat is not None)
        b.heartbeat()
        assert await until(lambda: bool(net.problems))
        assert "duplicate system id" in net.problems[0]
        assert net.vehicles[5].peer == ("127.0.0.1", a.port)  # the first claimant keeps the id
        a.close()
        b.close()


async def test_autopilot_other_than_expected_is_reported():
    async with Network() as net:
        addr = await _listen(net)
        net.expect(4, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        fake = await FakeVehicle(4, addr, autopilot=mavlink.MAV_AUTOPILOT_PX4).start()
        fake.heartbeat()
        assert await until(lambda: net.vehicles[4].autopilot_mismatch)
        assert "not the expected 3" in net.problems[0]
        fake.close()


async def test_shared_port_routes_by_system_id_and_addresses_setpoints():
    async with Network() as net:
        addr = await _listen(net)
        fakes = [await FakeVehicle(i, addr).start() for i in (1, 2, 3)]
        for f in fakes:
            f.heartbeat()
        assert await until(lambda: all(i in net.vehicles for i in (1, 2, 3)))
        for i in (1, 2, 3):
            assert net.send_velocity_ned(i, (float(i), 0.5, -0.25))
        assert await until(lambda: all(f.of_type("SET_POSITION_TARGET_LOCAL_NED") for f in fakes))
        for f in fakes:
            sp = f.of_type("SET_POSITION_TARGET_LOCAL_NED")
            assert len(sp) == 1  # each peer gets only its own setpoint
            m = sp[0]
            assert m.target_system == f.system_id and m.target_component == 1
            assert m.type_mask == VELOCITY_TYPE_MASK == 3527
            assert m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
            assert (m.vx, m.vy, m.vz) == pytest.approx((f.system_id, 0.5, -0.25))
        for f in fakes:
            f.close()


async def test_stream_requests_use_set_message_interval_per_message():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(7, addr).start()
        fake.heartbeat()
        assert await until(lambda: 7 in net.vehicles)
        results = await net.request_message_intervals(7, {33: 20.0, 245: 2.0})
        assert all(r.accepted for r in results)
        cmds = [(c.command, c.param1, c.param2) for c in fake.commands]
        assert cmds == [(511, 33.0, 50000.0), (511, 245.0, 500000.0)]
        fake.close()


async def test_sequence_gaps_count_as_lost_packets():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(9, addr).start()
        fake.heartbeat()  # seq 0
        fake.mav.seq = 5  # skip 4 packets
        fake.heartbeat()
        assert await until(lambda: 9 in net.vehicles and net.vehicles[9].stats.received == 2)
        st = net.vehicles[9].stats
        assert st.lost == 4
        assert st.quality == pytest.approx(2 / 6)
        fake.close()


def test_recent_loss_follows_the_loss_of_the_last_hundred_packets_or_so():
    st = LinkStats()
    rng = np.random.default_rng(1)
    seq = 0
    for k in range(2000):
        st.on_packet(1, seq % 256, float(k))
        seq += 1 + int(rng.random() < 0.5) + int(rng.random() < 0.25)  # 1 in 2 misses one, 1 in 4 another
    expected = 0.75 / 1.75  # misses per packet sent
    assert st.recent_loss == pytest.approx(expected, abs=0.1)
    for k in range(500):  # then a clean link: it forgets
        st.on_packet(1, seq % 256, 2000.0 + k)
        seq += 1
    assert st.recent_loss < 0.01
    assert st.lost > 1000  # the total is kept


async def test_signing_accepts_signed_peer_rejects_unsigned_and_signs_outgoing():
    key = bytes(range(32))
    async with Network(signing_key=key, heartbeat_hz=20.0) as net:
        addr = await _listen(net)
        unsigned = await FakeVehicle(1, addr).start()
        signed = await FakeVehicle(2, addr, signing_key=key).start()
        unsigned.heartbeat()
        signed.heartbeat()
        assert await until(lambda: 2 in net.vehicles)
        await asyncio.sleep(0.1)
        assert 1 not in net.vehicles
        assert net.bad_packets >= 1
        # The signed peer verifies our heartbeat with the shared key.
        assert await until(lambda: bool(signed.of_type("HEARTBEAT")))
        assert signed.of_type("HEARTBEAT")[0].get_signed()
        unsigned.close()
        signed.close()


async def test_obstacle_distance_becomes_ned_bearings_and_ranges():
    async with Network() as net:
        addr = await _listen(net)
        fake = await FakeVehicle(1, addr).start()
        fake.heartbeat()
        fake.send(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 1.5707963, 0, 0, 0))
        distances = [65535] * 72
        distances[0] = 500  # 5 m dead ahead
        distances[2] = 2001  # beyond max: nothing there
        fake.send(
            mavlink.MAVLink_obstacle_distance_message(
                0, 0, distances, 5, 20, 2000, 0.0, 0.0, mavlink.MAV_FRAME_BODY_FRD
            )
        )
        assert await until(lambda: 1 in net.vehicles and net.vehicles[1].sensed is not None)
        s = net.vehicles[1].sensed
        assert s is not None
        assert list(s.distance_m) == [5.0]
        assert s.bearing_ned_rad[0] == pytest.approx(1.5707963)  # forward = east when yaw 90
        fake.close()


async def test_tcp_stream_transport_and_tap_see_traffic():
    peer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    got: list[bytes] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(peer.heartbeat_encode(2, 3, 0, 4, 3, 3).pack(peer))
        await writer.drain()
        got.append(await reader.read(1024))
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    seen: list[str] = []
    async with Network() as net:
        net.taps.append(lambda d, raw, t: seen.append(d))
        await net.open(f"tcp://127.0.0.1:{port}")
        assert await until(lambda: 1 in net.vehicles and net.vehicles[1].autopilot == 3)
        assert net.vehicles[1].custom_mode == 4
        assert await until(lambda: bool(got))
        assert got[0][0] == 0xFD  # MAVLink 2 from us
        assert "in" in seen and "out" in seen
    server.close()


async def test_open_errors_are_link_errors():
    async with Network() as net:
        with pytest.raises(LinkError, match="serial"):
            await net.open("serial:///dev/ttyUSB0:57600")
        with pytest.raises(LinkError, match="cannot connect"):
            await net.open("tcp://127.0.0.1:1")


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("localhost:14540", "SCHEME://"),
        ("udpin://:notaport", "not a number"),
        ("udpin://:70000", "out of range"),
        ("udpout://:14540", "destination host"),
        ("ftp://x:1", "unknown scheme"),
        ("tcpin://:x", "not a number"),
        ("serial://", "device path"),
    ],
)
def test_bad_urls_say_why(url, reason):
    with pytest.raises(UrlError, match=reason):
        parse_url(url)


def test_url_forms():
    assert parse_url("udp://:14540").key == "udpin://0.0.0.0:14540"
    assert parse_url("udpout://127.0.0.1:14550").scheme == "udpout"
    assert parse_url("serial:///dev/ttyACM0?baud=921600").port == 921600
    assert parse_url("serial:///dev/ttyACM0:115200").host == "/dev/ttyACM0"


async def test_tcpin_accepts_vehicles_and_answers_each_connection():
    async with Network(heartbeat_hz=20.0) as net:
        t = await net.open("tcpin://127.0.0.1:0")
        addr = t.local_address
        assert addr is not None
        streams = []
        for sid in (1, 2):
            reader, writer = await asyncio.open_connection(*addr)
            mav = mavlink.MAVLink(None, srcSystem=sid, srcComponent=1)
            writer.write(mav.heartbeat_encode(2, 12, 0, 0, 3, 3).pack(mav))
            await writer.drain()
            streams.append((reader, writer))
        assert await until(lambda: 1 in net.vehicles and 2 in net.vehicles)
        assert net.vehicles[1].peer != net.vehicles[2].peer
        assert net.send_velocity_ned(2, (1.0, 0.0, 0.0))
        parser = mavlink.MAVLink(None, 2, 1)
        got: list[Any] = []

        def seen(kind: str) -> bool:
            return any(m.get_type() == kind for m in got)

        async with asyncio.timeout(3.0):
            while not (seen("SET_POSITION_TARGET_LOCAL_NED") and seen("HEARTBEAT")):
                got += parser.parse_buffer(await streams[1][0].read(4096)) or []
        sp = next(m for m in got if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
        assert sp.target_system == 2
        assert any(m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_GCS for m in got)
        for _, w in streams:
            w.close()
