"""The SITL's own MAVLink 2 framing is byte-identical to pymavlink's, signed or not."""

from __future__ import annotations

import hashlib

from pymavlink.dialects.v20 import common as mavlink

from sitl_sim.codec import Decoder, Encoder

KEY = hashlib.sha256(b"k").digest()


def _reference(msg, seq: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    mav.seq = seq
    packed: bytes = msg.pack(mav)
    return packed


def test_hot_packers_match_pymavlink_byte_for_byte() -> None:
    enc = Encoder(7, 1)
    enc.seq = 250
    ours = [
        enc.local_position_ned(1234, 1.5, -2.25, -10.0, 0.5, 0.0, -0.125),
        enc.global_position_int(1234, 473977420, 85455940, 498000, 10000, -12, 0, 34, 9000),
        enc.attitude(1234, 0.1, -0.2, 3.0),
        enc.obstacle_distance(1234000, [100 + k for k in range(72)], 10, 2000, 0, 5.0, 1),
    ]
    refs = [
        mavlink.MAVLink_local_position_ned_message(1234, 1.5, -2.25, -10.0, 0.5, 0.0, -0.125),
        mavlink.MAVLink_global_position_int_message(
            1234, 473977420, 85455940, 498000, 10000, -12, 0, 34, 9000
        ),
        mavlink.MAVLink_attitude_message(1234, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0),
        mavlink.MAVLink_obstacle_distance_message(
            1234000, 0, [100 + k for k in range(72)], 5, 10, 2000, 5.0, 0.0, 1
        ),
    ]
    for k, (frame, ref) in enumerate(zip(ours, refs, strict=True)):
        assert frame == _reference(ref, (250 + k) & 0xFF)
    assert enc.seq == (250 + 4) & 0xFF  # wrapped


def test_generic_encode_matches_pymavlink_including_an_id_field() -> None:
    # BATTERY_STATUS has a field called "id": the frame must still carry msgid 147.
    msg = mavlink.MAVLink_battery_status_message(3, 0, 1, 2500, [4000] * 4 + [65535] * 6, 100, -1, -1, 77)
    enc = Encoder(7, 1)
    assert enc.encode(msg) == _reference(msg, 0)


def test_signed_frames_verify_with_the_key_only() -> None:
    enc = Encoder(7, 1, signing_key=KEY)
    frames = [enc.local_position_ned(k, 0, 0, 0, 0, 0, 0) for k in range(3)]
    good = Decoder(KEY)
    assert [m.time_boot_ms for f in frames for m in good.decode(f)] == [0, 1, 2]
    bad = Decoder(hashlib.sha256(b"other").digest())
    assert [m for f in frames for m in bad.decode(f)] == [] and bad.rejected == 3
    # replay of an old frame on the same stream is rejected
    assert good.decode(frames[0]) == []


def test_decoder_drops_garbage_and_keeps_datagrams_separate() -> None:
    dec = Decoder()
    enc = Encoder(1)
    whole = enc.local_position_ned(5, 0, 0, 0, 0, 0, 0)
    assert dec.decode(whole[:10]) == []  # truncated: dropped, not carried over
    assert [m.time_boot_ms for m in dec.decode(whole)] == [5]
    assert dec.decode(b"\x00\xff" * 50) == []
    two = enc.local_position_ned(6, 0, 0, 0, 0, 0, 0) + enc.local_position_ned(7, 0, 0, 0, 0, 0, 0)
    assert [m.time_boot_ms for m in dec.decode(two)] == [6, 7]
