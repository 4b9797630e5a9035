"""Outgoing streams: sequence numbers per destination, signing timestamps from the wall clock.

Issue 10, item 6: the signing timestamp was read from the wall clock once and then
counted up by one per frame (21 s behind after a 21 s flight), and one sequence
counter served every link (a vehicle on a port of its own saw ~85 % loss).
"""

from __future__ import annotations

import asyncio
import itertools
import time
from datetime import UTC, datetime
from types import SimpleNamespace
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.codec import Encoder
from swarmctl.link.framing import SIGNING_EPOCH_UNIX_S
from swarmctl.link.network import Network
from tests.link.fake_vehicle import FakeVehicle, until

KEY = bytes(range(32))
_HB = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)


def _timestamp(frame: bytes) -> int:
    assert frame[2] & 1, "not signed"
    return int.from_bytes(frame[-12:-6], "little")


def _link_id(frame: bytes) -> int:
    return frame[-13]


class FakeWallClock:
    """Stands in for ``time.time_ns`` (what the encoder reads) and ``time.time``."""

    def __init__(self, start_s: float) -> None:
        self.ns = int(start_s * 1e9)

    def advance(self, s: float) -> None:
        self.ns += round(s * 1e9)

    def time_ns(self) -> int:
        return self.ns

    def time(self) -> float:
        return self.ns / 1e9

    def units(self) -> int:
        """The wall clock in signing units: 10 us since 2015-01-01 00:00 UTC."""
        return self.ns // 10_000 - int(SIGNING_EPOCH_UNIX_S) * 100_000


@pytest.fixture
def wall(monkeypatch: pytest.MonkeyPatch) -> FakeWallClock:
    clock = FakeWallClock(1_750_000_000.0)
    monkeypatch.setattr(time, "time_ns", clock.time_ns)
    monkeypatch.setattr(time, "time", clock.time)
    return clock


def test_signing_epoch_is_2015_utc_as_pymavlink_counts_it(wall: FakeWallClock):
    assert datetime(2015, 1, 1, tzinfo=UTC).timestamp() == SIGNING_EPOCH_UNIX_S
    # pymavlink's own receiver setup (mavutil.setup_signing) stamps "now" the same way.
    ref = SimpleNamespace(mav=mavlink.MAVLink(None))
    mavutil.mavfile.setup_signing(ref, KEY, sign_outgoing=True, link_id=0)
    ours = _timestamp(Encoder(signing_key=KEY).pack(_HB))
    assert ours == ref.mav.signing.timestamp == wall.units()


def test_timestamps_follow_the_wall_clock_over_a_minute_and_never_decrease(wall: FakeWallClock):
    enc = Encoder(signing_key=KEY)
    links = [enc.link(("udpin://127.0.0.1:14540", ("127.0.0.1", 1000 + i))) for i in range(3)]
    stamps: dict[int, list[int]] = {link.link_id: [] for link in links}
    lag_units = []
    # 60 s at 20 Hz: one setpoint per link per tick, a heartbeat per link every second.
    for tick in range(1200):
        for i, link in enumerate(links):
            frame = enc.velocity_setpoint(tick, i + 1, 1, (1.0, 0.0, 0.0), 0x0DC7, link=link)
            stamps[link.link_id].append(_timestamp(frame))
            lag_units.append(wall.units() - _timestamp(frame))
            if tick % 20 == 0:
                stamps[link.link_id].append(_timestamp(enc.pack(_HB, link)))
        wall.advance(0.05)
    assert max(abs(x) for x in lag_units) <= 2  # a frame's own 10 us, not seconds
    for series in stamps.values():
        assert all(b > a for a, b in itertools.pairwise(series))
    last = max(s[-1] for s in stamps.values())
    assert abs(last - wall.units()) < 100_000 // 20 + 10  # the last tick: within 50 ms

    # The wall clock steps back 5 s (NTP, a VM resumed): timestamps go on counting up.
    before = {lid: s[-1] for lid, s in stamps.items()}
    wall.advance(-5.0)
    for _ in range(40):
        for link in links:
            ts = _timestamp(enc.velocity_setpoint(0, 1, 1, (0.0, 0.0, 0.0), 0x0DC7, link=link))
            assert ts == before[link.link_id] + 1
            before[link.link_id] = ts
        wall.advance(0.05)
    # ... and follow the wall clock again once it has caught up.
    wall.advance(5.0)
    ts = _timestamp(enc.pack(_HB, links[0]))
    assert ts == wall.units() > before[links[0].link_id]


def test_frames_within_one_10us_tick_still_increase(wall: FakeWallClock):
    enc = Encoder(signing_key=KEY)
    frames = [enc.timesync(0, k, 1, 1) for k in range(50)]  # the clock does not move
    stamps = [_timestamp(f) for f in frames]
    assert stamps == list(range(wall.units(), wall.units() + 50))


def test_each_link_has_its_own_sequence_and_link_id_across_both_packing_paths():
    enc = Encoder(signing_key=KEY)
    a, b = enc.link("a"), enc.link("b")
    assert enc.link("a") is a and (a.link_id, b.link_id) == (0, 1)
    out: dict[str, list[bytes]] = {"a": [], "b": []}
    for k in range(300):  # interleaved, past the 8-bit wrap
        name, link = ("a", a) if k % 3 else ("b", b)
        if k % 2:
            out[name].append(enc.pack(_HB, link))
        else:
            out[name].append(enc.velocity_setpoint(k, 2, 1, (1.0, 0.0, 0.0), 0x0DC7, link=link))
    for frames in out.values():
        seqs = [f[4] for f in frames]
        assert seqs == [k % 256 for k in range(len(frames))]
    assert {_link_id(f) for f in out["a"]} == {0} and {_link_id(f) for f in out["b"]} == {1}
    # pymavlink accepts both streams, each verified on its own (link id, system, component).
    rx = mavlink.MAVLink(None)
    mavutil.mavfile.setup_signing(SimpleNamespace(mav=rx), KEY, sign_outgoing=False, link_id=0)
    for frame in out["a"] + out["b"]:
        msgs = rx.parse_buffer(frame)
        assert msgs is not None and msgs[0].get_type() != "BAD_DATA" and msgs[0].get_signed()
    assert rx.signing.goodsig_count == 300 and rx.signing.badsig_count == 0


def test_link_ids_wrap_at_256_and_share_the_timestamp_there(wall: FakeWallClock):
    enc = Encoder(signing_key=KEY)
    links = [enc.link(k) for k in range(257)]
    assert links[256].link_id == links[0].link_id == 0
    t0 = _timestamp(enc.pack(_HB, links[0]))
    assert _timestamp(enc.pack(_HB, links[256])) == t0 + 1  # one (system, component, link id)


# ---------------------------------------------------------------- the network's destinations


def _stream(fake: FakeVehicle) -> list[Any]:
    """What a fake received from the ground station, in arrival order."""
    return [m for m in fake.received if m.get_srcSystem() == 255]


def _assert_gapless(msgs: list[Any]) -> None:
    seqs = [m.get_seq() for m in msgs]
    gaps = [(a, b) for a, b in itertools.pairwise(seqs) if b != (a + 1) % 256]
    assert not gaps, f"sequence gaps {gaps[:5]} in {len(seqs)} packets"


async def test_every_destination_sees_its_own_gapless_signed_stream():
    """Per-vehicle ports, a shared port (two system ids from one socket), one port with two
    peers, and a udpout link: the ground station's packets to each are numbered 0, 1, 2..."""
    async with Network(signing_key=KEY, heartbeat_hz=20.0, timesync_hz=10.0) as net:
        own = []
        for sid in (1, 2, 3):  # a port per vehicle, as in the 6-port demo
            t = await net.open("udpin://127.0.0.1:0")
            assert t.local_address is not None
            own.append(await FakeVehicle(sid, t.local_address, signing_key=KEY).start())
        shared_t = await net.open("udpin://127.0.0.1:0")
        assert shared_t.local_address is not None
        # Two vehicles behind one radio: system ids 4 and 5 from one socket.
        radio = await FakeVehicle(4, shared_t.local_address, signing_key=KEY).start()
        second = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)
        second.signing.secret_key = KEY
        second.signing.link_id = 2
        second.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)
        second.signing.sign_outgoing = True
        # One port, two senders: two destinations on one transport.
        peers_t = await net.open("udpin://127.0.0.1:0")
        assert peers_t.local_address is not None
        p6 = await FakeVehicle(6, peers_t.local_address, signing_key=KEY).start()
        p7 = await FakeVehicle(7, peers_t.local_address, signing_key=KEY).start()
        # udpout: we speak first, from an ephemeral port the fake learns afterwards.
        out_fake = await FakeVehicle(8, ("127.0.0.1", 9), signing_key=KEY).start()
        out_t = await net.open(f"udpout://127.0.0.1:{out_fake.port}")
        assert out_t.local_address is not None
        out_fake.gcs_address = ("127.0.0.1", out_t.local_address[1])
        fakes = [*own, radio, p6, p7, out_fake]

        def heartbeats() -> None:
            for f in fakes:
                f.heartbeat()
            radio.send_raw(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(second))

        heartbeats()
        ids = [1, 2, 3, 4, 5, 6, 7, 8]
        assert await until(lambda: all(net.vehicles.get(i) and net.vehicles[i].transport for i in ids))
        for tick in range(60):  # 3 s at 20 Hz: setpoints, heartbeats, timesync, a command
            if tick % 10 == 0:
                heartbeats()
            assert all(net.send_velocities_ned(ids, [(1.0, 0.0, 0.0)] * len(ids)))
            if tick == 30:
                await asyncio.gather(*(net.request_message(i, 242) for i in ids))
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)

        for f in fakes:
            msgs = _stream(f)
            assert len(msgs) > 60, (f.system_id, len(msgs))
            _assert_gapless(msgs)
            assert f.rx.signing.badsig_count == 0
            assert all(m.get_signed() for m in msgs)
            types = {m.get_type() for m in msgs}
            assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "TIMESYNC"} <= types
            assert len({m.get_link_id() for m in msgs}) == 1
        # The shared radio carries both vehicles' setpoints on its one stream.
        targets = {m.target_system for m in _stream(radio) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"}
        assert targets == {4, 5}
        # Each destination has a link id of its own.
        link_ids = [_stream(f)[0].get_link_id() for f in fakes]
        assert len(set(link_ids)) == len(fakes)
        for f in fakes:
            f.close()
