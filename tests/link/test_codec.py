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
