"""Fuzz: the controller's MAVLink receive path (``Network._on_bytes`` -> ``Decoder`` -> handlers).

Properties, for random bytes, garbled frames (truncated, bit flips, bad CRC, wrong length,
unknown message id, missing or wrong signature, junk around a frame) and well-formed frames
of any field values:

- nothing escapes and nothing is logged as an error (a handler's exception is caught and
  logged by ``Network._route``: that counts as a failure here);
- bytes that hold no valid frame change nothing: not the vehicles (position, mode, link
  statistics, clocks), not the set of vehicles, peers or decoders, no reply is sent; and
  they are counted in ``Network.bad_packets`` (an unknown message id is not counted: it may
  be a dialect message of a real vehicle);
- a well-formed frame never leaves a non-finite or out-of-range value in a vehicle's state;
  one with impossible values (latitude past 90 degrees, a NaN position or yaw) is dropped
  and counted;
- a sample older than the newest by less than the reboot threshold is dropped;
- garbage between valid frames of one datagram hides none of them;
- a forged frame (right CRC, wrong signature) does not lock the genuine vehicle out.

Most tests call the datagram handler directly (fast); ``test_real_udp_garbage_...`` sends
over loopback UDP to a listening ``Network``.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import socket
import time
from typing import Any

from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.codec import Decoder
from swarmctl.link.framing import frame_v2
from swarmctl.link.network import Network
from swarmctl.link.transport import Peer, Transport
from swarmctl.link.vehicle import VehicleState
from swarmctl.urls import parse_url
from tests.fuzz.support import KEY, frames, freeze, fuzz_settings, garbled, no_errors_logged, oracle
from tests.link.fake_vehicle import FakeVehicle, until

SYSID = 3
VEHICLE: Peer = ("127.0.0.1", 14580)
STRANGER: Peer = ("127.0.0.1", 40000)
NOW_S = 1000.0
BOOT_MS = 50_000
LAT, LON, ALT = 47.3977419, 8.5455938, 488.0

# The message types the network has handlers for.
HANDLED = [
    mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_global_position_int_message,
    mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_extended_sys_state_message,
    mavlink.MAVLink_sys_status_message, mavlink.MAVLink_gps_raw_int_message,
    mavlink.MAVLink_home_position_message, mavlink.MAVLink_gps_global_origin_message,
    mavlink.MAVLink_attitude_message, mavlink.MAVLink_statustext_message,
    mavlink.MAVLink_obstacle_distance_message, mavlink.MAVLink_command_ack_message,
    mavlink.MAVLink_param_value_message, mavlink.MAVLink_timesync_message,
]  # fmt: skip


class FrozenClock:
    """Controller time that stands still, so a snapshot's times compare equal."""

    def __init__(self, now_s: float = NOW_S) -> None:
        self.t = now_s

    def now(self) -> float:
        return self.t

    def wall_s(self, seconds: float) -> float:
        return seconds

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(min(max(seconds, 0.0), 0.05))

    async def sleep_until(self, deadline: float) -> None:
        await asyncio.sleep(0.05)


class StubTransport(Transport):
    """A listening datagram link with no socket: records what the network sends."""

    addresses_peers = True

    def __init__(self, url: str = "udpin://127.0.0.1:14550", datagram: bool = True) -> None:
        super().__init__(parse_url(url))
        self.is_datagram = datagram
        self.sent: list[tuple[bytes, Peer]] = []

    def send(self, data: bytes, peer: Peer = None) -> None:
        self.sent.append((bytes(data), peer))

    def close(self) -> None:
        pass


def _sender(signing_key: bytes | None) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=1)
    if signing_key is not None:
        mav.signing.secret_key = signing_key
        mav.signing.link_id = 1
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        mav.signing.sign_outgoing = True
    return mav


def _baseline_frames(signing_key: bytes | None) -> list[bytes]:
    """What a flying PX4 vehicle has said: every handled telemetry message once."""
    mav = _sender(signing_key)
    msgs = [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                          mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128,
                                          6 << 16, mavlink.MAV_STATE_ACTIVE, 3),
        mavlink.MAVLink_global_position_int_message(BOOT_MS, round(LAT * 1e7), round(LON * 1e7),
                                                    round((ALT + 10.0) * 1000), 10_000, 100, -200, 0, 9000),
        mavlink.MAVLink_local_position_ned_message(BOOT_MS, 1.0, 2.0, -10.0, 1.0, -2.0, 0.0),
        mavlink.MAVLink_attitude_message(BOOT_MS, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0),
        mavlink.MAVLink_home_position_message(round(LAT * 1e7), round(LON * 1e7), round(ALT * 1000),
                                              0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0),
        mavlink.MAVLink_gps_global_origin_message(round(LAT * 1e7), round(LON * 1e7), round(ALT * 1000)),
        mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR),
        mavlink.MAVLink_sys_status_message(0xFFFF, 0xFFFF, 0xFFFF, 0, 12000, -1, 80, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_gps_raw_int_message(0, 3, round(LAT * 1e7), round(LON * 1e7), 0, 0, 0, 0, 0, 10,
                                            h_acc=500),
        mavlink.MAVLink_obstacle_distance_message(0, mavlink.MAV_DISTANCE_SENSOR_LASER, [500] * 72, 5, 10,
                                                  1000, 5.0, 0.0, mavlink.MAV_FRAME_LOCAL_NED),
        mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, b"Takeoff detected"),
    ]
    return [m.pack(mav) for m in msgs]


def flying_network(
    signing_key: bytes | None = None, *, datagram: bool = True
) -> tuple[Network, StubTransport]:
    """A network that has heard vehicle 3 (``VEHICLE``) say all it says in flight."""
    net = Network(clock=FrozenClock(), signing_key=signing_key, timesync_hz=0.0)
    t = StubTransport(datagram=datagram)
    net.transports[t.endpoint.key] = t
    net._peers[t.endpoint.key] = set()
    # Signed afresh each time: pymavlink refuses a new stream whose timestamp is over a minute old.
    for frame in _baseline_frames(signing_key):
        net._on_bytes(frame, VEHICLE, t)
    v = net.vehicles[SYSID]
    assert v.global_position is not None and v.sensed is not None and v.home is not None, "baseline"
    assert net.bad_packets == 0
    return net, t


def network_state(net: Network, t: StubTransport) -> Any:
    """Everything a datagram could change, frozen for comparison."""
    return freeze({
        "vehicles": net.vehicles,
        "problems": net.problems,
        "unexpected_acks": net.unexpected_acks,
        "peers": net._peers,
        "decoders": sorted(repr(k) for k in net._decoders),
        "sent": len(t.sent),
    })


def _holds_no_valid_frame(data: bytes, signing_key: bytes | None) -> bool:
    """No valid frame from a vehicle starts anywhere in ``data``. At every start byte: our
    decoder resynchronises inside a packet whose CRC fails (swarmctl/link/codec.py), where
    pymavlink's parser skips the packet's whole claimed length (``fe 00`` then a whole frame:
    it loses the frame, which is there)."""
    starts = [0, *(i for i, b in enumerate(data) if i and b in (0xFD, 0xFE))]
    return not any(m.get_srcSystem() not in (0, 255) for i in starts for m in oracle(data[i:], signing_key))


def _starts_like_a_frame(data: bytes) -> bool:
    return bool(data) and data[0] in (0xFD, 0xFE)


def _feed_garbage(data: bytes, peer: Peer, signing_key: bytes | None) -> None:
    net, t = flying_network(signing_key)
    before = network_state(net, t)
    bad = net.bad_packets
    with no_errors_logged():
        net._on_bytes(data, peer, t)
    if _holds_no_valid_frame(data, signing_key):
        assert network_state(net, t) == before
        if data and not _only_unknown_ids(data):
            assert net.bad_packets > bad
    assert_sane(net)


def _only_unknown_ids(data: bytes) -> bool:
    """Whether our own decoder reads ``data`` as frames of message ids the dialect lacks only."""
    decoder = Decoder()
    msgs = decoder.feed_datagram(data)
    return decoder.bad == 0 and all(m.get_type().startswith("UNKNOWN") for m in msgs)


# ------------------------------------------------------------------ invariants

def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _geo_ok(lat: float, lon: float, alt: float) -> bool:
    return _finite(lat, lon, alt) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0


def assert_sane(net: Network) -> None:
    """No vehicle holds a value the controller could not use."""
    for v in net.vehicles.values():
        _assert_vehicle_sane(v)


def _assert_vehicle_sane(v: VehicleState) -> None:
    gp = v.global_position
    if gp is not None:
        assert _geo_ok(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m), gp
        assert _finite(gp.relative_alt_m, *gp.velocity_ned_m_s, gp.time, gp.sample_time), gp
        assert gp.heading_deg is None or _finite(gp.heading_deg)
    for point in (v.home, v.ekf_origin):
        assert point is None or _geo_ok(*point), point
    for vec in (v.local_position_ned_m, v.local_velocity_ned_m_s):
        assert vec is None or _finite(*vec), vec
    assert v.yaw_rad is None or _finite(v.yaw_rad), v.yaw_rad
    if v.sensed is not None:
        assert _finite(*v.sensed.bearing_ned_rad.tolist(), *v.sensed.distance_m.tolist(), v.sensed.time)
    assert v.gps_h_acc_m is None or (_finite(v.gps_h_acc_m) and v.gps_h_acc_m > 0.0)


# ------------------------------------------------------------------ random bytes

random_bytes = st.one_of(
    st.binary(max_size=600),
    # a start byte first, so the framing code is reached rather than the resync loop
    st.tuples(st.sampled_from([b"\xfd", b"\xfe"]), st.binary(max_size=300)).map(b"".join),
)


@fuzz_settings(300)
@given(data=random_bytes, own_peer=st.booleans(), signed=st.booleans())
def test_random_bytes_change_nothing_and_are_counted(data: bytes, own_peer: bool, signed: bool) -> None:
    _feed_garbage(data, VEHICLE if own_peer else STRANGER, KEY if signed else None)


# ------------------------------------------------------------------ garbled frames

@st.composite
def _garbled_frames(draw: Any, signing_key: bytes | None) -> bytes:
    _, frame = draw(frames(HANDLED, system_ids=st.sampled_from([SYSID, SYSID, 7]), signing_key=signing_key))
    out: bytes = draw(garbled(frame))
    return out


@fuzz_settings(200)
@given(data=_garbled_frames(None), own_peer=st.booleans())
def test_garbled_frames_change_nothing_and_are_counted(data: bytes, own_peer: bool) -> None:
    _feed_garbage(data, VEHICLE if own_peer else STRANGER, None)


@fuzz_settings(200)
@given(data=_garbled_frames(KEY), own_peer=st.booleans())
def test_garbled_signed_frames_change_nothing_on_a_signed_link(data: bytes, own_peer: bool) -> None:
    _feed_garbage(data, VEHICLE if own_peer else STRANGER, KEY)


@fuzz_settings(100)
@given(msg_frame=frames(HANDLED, system_ids=st.sampled_from([SYSID, 7])))
def test_unsigned_frames_are_refused_and_counted_on_a_signed_link(msg_frame: tuple[Any, bytes]) -> None:
    _, frame = msg_frame
    net, t = flying_network(KEY)
    before = network_state(net, t)
    with no_errors_logged():
        net._on_bytes(frame, VEHICLE, t)
    assert network_state(net, t) == before
    assert net.bad_packets == 1


@fuzz_settings(100)
@given(
    timestamp=st.one_of(st.integers(0, 2**48 - 1), st.just(2**48 - 1)),
    link_id=st.sampled_from([1, 1, 0, 255]),
    flip=st.integers(1, 255),
    where=st.integers(0, 5),
)
def test_a_forged_signature_does_not_lock_the_vehicle_out(
    timestamp: int, link_id: int, flip: int, where: int
) -> None:
    """pymavlink keeps a stream's timestamp before it checks the signature: one forged frame
    with a far-future timestamp would make every genuine frame after it 'old'."""
    net, t = flying_network(KEY)
    payload = mavlink.MAVLink_global_position_int_message(
        BOOT_MS + 100, round(10.0 * 1e7), round(20.0 * 1e7), 0, 0, 0, 0, 0, 0,
    ).pack(mavlink.MAVLink(None))[10:-2]
    forged = bytearray(frame_v2(33, 104, payload, 9, SYSID, 1, (KEY, link_id, timestamp)))
    forged[-6 + where] ^= flip
    before = network_state(net, t)
    with no_errors_logged():
        net._on_bytes(bytes(forged), VEHICLE, t)
    assert network_state(net, t) == before and net.bad_packets == 1
    # The genuine vehicle goes on, on the stream the forgery named.
    genuine = _sender(KEY)
    genuine.signing.link_id = link_id
    lon_e7 = round(LON * 1e7) + 10  # 10 cm east, 0.2 s later: plausible (swarmctl.link.trust)
    net._on_bytes(mavlink.MAVLink_global_position_int_message(
        BOOT_MS + 200, round(LAT * 1e7), lon_e7, round((ALT + 10.0) * 1000), 10_000, 100, -200, 0, 9000,
    ).pack(genuine), VEHICLE, t)
    gp = net.vehicles[SYSID].global_position
    assert gp is not None and gp.lon_deg == lon_e7 * 1e-7, ("genuine frame refused", net.problems)


# ------------------------------------------------------------------ well-formed, any values

def _impossible(cls: Any, msg: Any) -> bool:
    """Values no real vehicle sends, which the network must drop (and count)."""
    name = cls.msgname
    if name == "GLOBAL_POSITION_INT":
        return bool(abs(msg.lat) > 90e7 or abs(msg.lon) > 180e7)
    if name in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
        return bool(abs(msg.latitude) > 90e7 or abs(msg.longitude) > 180e7)
    if name == "LOCAL_POSITION_NED":
        return not _finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if name == "ATTITUDE":
        return not _finite(msg.yaw)
    if name == "OBSTACLE_DISTANCE":
        step = msg.increment_f if msg.increment_f > 0.0 else float(msg.increment)
        return not _finite(msg.angle_offset, step)
    return False


@fuzz_settings(300)
@given(msg_frame=frames(HANDLED, system_ids=st.sampled_from([SYSID, SYSID, SYSID, 7])),
       own_peer=st.booleans())
def test_well_formed_frames_of_any_values_leave_a_sane_state(
    msg_frame: tuple[Any, bytes], own_peer: bool
) -> None:
    cls, frame = msg_frame
    net, t = flying_network()
    before = freeze(net.vehicles[SYSID])
    bad = net.bad_packets
    with no_errors_logged():
        net._on_bytes(frame, VEHICLE if own_peer else STRANGER, t)
    assert_sane(net)
    msg = mavlink.MAVLink(None).decode(bytearray(frame))
    if _impossible(cls, msg) and msg.get_srcSystem() == SYSID:
        v = net.vehicles[SYSID]
        for name in ("global_position", "home", "ekf_origin", "local_position_ned_m", "yaw_rad", "sensed"):
            assert freeze(getattr(v, name)) == dict(before[1])[name], name
        if own_peer:
            assert net.bad_packets == bad + 1


@fuzz_settings(100)
@given(back_ms=st.integers(0, 1999), lat=st.floats(-89.0, 89.0))
def test_a_sample_older_than_the_newest_is_dropped(back_ms: int, lat: float) -> None:
    """time_boot_ms going back (less than the 2 s reboot threshold): reordered, dropped."""
    net, t = flying_network()
    v = net.vehicles[SYSID]
    before = freeze((v.global_position, v.boot_time, v.timesync))
    dropped = v.positions_dropped
    frame = mavlink.MAVLink_global_position_int_message(
        BOOT_MS - back_ms, round(lat * 1e7), 0, 0, 0, 0, 0, 0, 0).pack(_sender(None))
    net._on_bytes(frame, VEHICLE, t)
    assert freeze((v.global_position, v.boot_time, v.timesync)) == before
    assert v.positions_dropped == dropped + 1


@fuzz_settings(50)
@given(back_ms=st.integers(2000, 2**31), north_e7=st.integers(-20, 20))
def test_time_boot_ms_far_back_is_a_reboot_and_is_taken(back_ms: int, north_e7: int) -> None:
    """Once the old clock has been quiet for a while (swarmctl.link.trust: ``quiet_s``)."""
    net, t = flying_network()
    assert isinstance(net.clock, FrozenClock)
    net.clock.t += 5.0
    v = net.vehicles[SYSID]
    lat_e7 = round(LAT * 1e7) + north_e7
    frame = mavlink.MAVLink_global_position_int_message(
        (BOOT_MS - back_ms) % 2**32, lat_e7, round(LON * 1e7), round((ALT + 10.0) * 1000), 10_000,
        0, 0, 0, 9000).pack(_sender(None))
    with no_errors_logged():
        net._on_bytes(frame, VEHICLE, t)
    gp = v.global_position
    assert gp is not None and gp.lat_deg == lat_e7 * 1e-7, net.problems
    assert v.boot_time.reboots == 1
    assert_sane(net)


# ------------------------------------------------------------------ framing recovery

_junk = st.binary(min_size=1, max_size=60).map(lambda b: bytes(x for x in b if x not in (0xFD, 0xFE)))


@fuzz_settings(150)
@given(parts=st.lists(st.tuples(frames(HANDLED, system_ids=st.just(SYSID)), _junk), min_size=1, max_size=6))
def test_garbage_between_frames_hides_none_of_them(parts: list[tuple[tuple[Any, bytes], bytes]]) -> None:
    data = b"".join(frame + junk for (_, frame), junk in parts)
    decoder = Decoder()
    msgs = decoder.feed_datagram(data)
    expected = [mavlink.MAVLink(None).decode(bytearray(frame)) for (_, frame), _ in parts]
    assert [(m.get_msgId(), m.get_seq()) for m in msgs] == [(m.get_msgId(), m.get_seq()) for m in expected]
    assert decoder.bad == sum(1 for _, junk in parts if junk)


@fuzz_settings(100)
@given(data=st.lists(st.one_of(random_bytes, _garbled_frames(None)), min_size=1, max_size=8),
       cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_garbage_on_a_stream_link_changes_no_vehicle(data: list[bytes], cuts: list[int]) -> None:
    """TCP / serial: the byte-at-a-time parser, chunks cut anywhere."""
    stream = b"".join(data)
    if not _holds_no_valid_frame(stream, None):
        return
    net, t = flying_network(datagram=False)
    before = freeze(net.vehicles)
    points = sorted({c % (len(stream) + 1) for c in cuts} | {0, len(stream)})
    with no_errors_logged():
        for a, b in itertools.pairwise(points):
            net._on_bytes(stream[a:b], None, t)
    assert freeze(net.vehicles) == before
    assert_sane(net)


# ------------------------------------------------------------------ over real UDP

def _udp_scenario(datagrams: list[tuple[bytes, bool]]) -> None:
    async def run() -> None:
        async with Network(timesync_hz=0.0) as net:
            transport = await net.open("udpin://127.0.0.1:0")
            addr = transport.local_address
            assert addr is not None
            fake = await FakeVehicle(SYSID, addr).start()
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.bind(("127.0.0.1", 0))
            stranger.setblocking(False)
            try:
                fake.heartbeat()
                fake.global_position(LAT, LON, ALT, time_boot_ms=BOOT_MS)
                assert await until(lambda: net.vehicle(SYSID).global_position is not None)
                await asyncio.sleep(0.01)
                v = net.vehicles[SYSID]
                before = freeze((net.vehicles, net.problems, net.unexpected_acks))
                peers_before = set(net._peers[transport.endpoint.key])
                bad, bytes_in = net.bad_packets, transport.bytes_in
                with no_errors_logged():
                    for data, own in datagrams:
                        if own:
                            fake.send_raw(data)
                        else:
                            stranger.sendto(data, addr)
                    total = bytes_in + sum(len(d) for d, _ in datagrams)
                    assert await until(lambda: transport.bytes_in >= total, 5.0), "datagrams lost on loopback"
                assert freeze((net.vehicles, net.problems, net.unexpected_acks)) == before
                assert net._peers[transport.endpoint.key] == peers_before  # the stranger is no peer
                if any(d and not _only_unknown_ids(d) for d, _ in datagrams):
                    assert net.bad_packets > bad
                # still listening: a genuine sample is taken
                fake.global_position(LAT + 1e-6, LON, ALT, time_boot_ms=BOOT_MS + 100)  # plausible
                assert await until(lambda: v.global_position is not None
                                   and v.global_position.time_boot_ms == BOOT_MS + 100)
            finally:
                stranger.close()
                fake.close()

    asyncio.run(asyncio.wait_for(run(), 20.0))


_udp_garbage = st.one_of(random_bytes.filter(lambda d: _holds_no_valid_frame(d, None) and len(d) > 0),
                         _garbled_frames(None).filter(lambda d: _holds_no_valid_frame(d, None)))


@fuzz_settings(10)
@given(datagrams=st.lists(st.tuples(_udp_garbage, st.booleans()), min_size=1, max_size=20))
def test_real_udp_garbage_changes_nothing_and_the_link_lives_on(datagrams: list[tuple[bytes, bool]]) -> None:
    _udp_scenario(datagrams)
