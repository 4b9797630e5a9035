"""The codec never raises on garbage, resynchronises inside a datagram, and round-trips."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.codec import Decoder, Encoder

_PEER = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
_GOOD = _PEER.global_position_int_encode(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(_PEER)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_never_raises(data: bytes):
    d = Decoder()
    d.feed_datagram(data)
    d.feed(data)  # the stream parser too


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=80).filter(lambda b: b"\xfd" not in b and b"\xfe" not in b))
def test_a_packet_after_garbage_in_one_datagram_is_still_decoded(junk: bytes):
    d = Decoder()
    msgs = d.feed_datagram(junk + _GOOD + _GOOD[:7])  # junk, a packet, a torn packet
    assert [m.get_type() for m in msgs] == ["GLOBAL_POSITION_INT"]
    assert msgs[0].get_srcSystem() == 7 and msgs[0].lat == 2
    assert d.bad >= 1  # the torn tail at least


def test_encoder_output_decodes_both_ways_and_signing_round_trips():
    key = bytes(range(32))
    enc = Encoder(255, 190, signing_key=key)
    raw = enc.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert raw[0] == 0xFD and raw[2] & 1  # MAVLink 2, signed
    assert [m.get_type() for m in Decoder(key).feed_datagram(raw)] == ["HEARTBEAT"]
    assert [m.get_type() for m in Decoder(key).feed(raw)] == ["HEARTBEAT"]
    wrong = Decoder(bytes(32))
    assert wrong.feed_datagram(raw) == [] and wrong.bad == 1


def test_a_wrongly_signed_packet_counts_once_whatever_its_signature_bytes():
    # The signature changes with the timestamp; a 0xFD/0xFE byte inside it once made a
    # second "bad packet" out of the rejected one's tail. 300 timestamps hit that often.
    key = bytes(range(32))
    enc = Encoder(255, 190, signing_key=key)
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    raws = [enc.pack(hb) for _ in range(300)]
    assert any(b"\xfd" in r[1:] or b"\xfe" in r[1:] for r in raws)  # the case is exercised
    for raw in raws:
        wrong = Decoder(bytes(32))
        assert wrong.feed_datagram(raw) == [] and wrong.bad == 1
        assert [m.get_type() for m in Decoder(key).feed_datagram(raw)] == ["HEARTBEAT"]


def _reference(key: bytes | None, seq: int, timestamp: int) -> mavlink.MAVLink:
    ref = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ref.seq = seq
    if key is not None:
        ref.signing.secret_key = key
        ref.signing.link_id = 0
        ref.signing.timestamp = timestamp
        ref.signing.sign_outgoing = True
    return ref


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(*[st.floats(-50, 50, width=32)] * 3),
    st.integers(1, 255),
    st.integers(0, 255),
    st.booleans(),
)
def test_fast_velocity_setpoint_is_byte_identical_to_pymavlink(velocity, target, seq, signed):
    key = bytes(range(32)) if signed else None
    enc = Encoder(255, 190, signing_key=key)
    link = enc.link()
    link.seq = seq
    fast = enc.velocity_setpoint(123456, target, 1, velocity, 0x0DC7)
    ts = int.from_bytes(fast[-12:-6], "little") if signed else 0  # stamped from the wall clock
    ref = _reference(key, seq, ts)
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        123456, target, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DC7,
        0.0, 0.0, 0.0, *velocity, 0.0, 0.0, 0.0, 0.0, 0.0,
    )  # fmt: skip
    assert fast == msg.pack(ref)
    assert link.seq == (seq + 1) % 256  # the stream's sequence advanced once


def test_sequence_numbers_advance_across_both_packing_paths():
    enc = Encoder(255, 190)
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    frames = [enc.pack(hb), enc.velocity_setpoint(1, 2, 1, (1.0, 0.0, 0.0), 0x0DC7), enc.pack(hb)]
    assert [f[4] for f in frames] == [0, 1, 2]  # byte 4 of a MAVLink 2 header is seq
    msgs = Decoder().feed_datagram(b"".join(frames))
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"]
    assert msgs[1].vx == 1.0 and msgs[1].type_mask == 0x0DC7 and msgs[1].target_system == 2
