"""MAVLink 2 framing of an already packed payload: header, CRC with CRC_EXTRA, signature.

The one place outside pymavlink that writes MAVLink frames, for the few hot
messages whose per-message cost matters (the controller's velocity setpoints at
250 vehicles x 20 Hz, the SITL's telemetry). pymavlink's generic ``pack`` builds
the same bytes several times slower; tests compare the two byte for byte.
Pure functions: the caller owns sequence numbers and signing timestamps.
"""

from __future__ import annotations

import hashlib
import hmac
import struct

__all__ = ["SIGNING_EPOCH_UNIX_S", "crc16_mcrf4xx", "frame_payload", "frame_v2", "signature_matches"]

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_INCOMPAT_SIGNED = 0x01
# MAVLink signing timestamps count 10 microsecond units since 2015-01-01 00:00 UTC
# (pymavlink's mavutil.setup_signing: epoch_offset = 1420070400).
SIGNING_EPOCH_UNIX_S = 1420070400.0
_EXTRA = [bytes((i,)) for i in range(256)]

try:  # the C CRC pymavlink itself uses when installed
    import fastcrc

    _mcrf4xx = fastcrc.crc16.mcrf4xx
except ImportError:  # pragma: no cover - machines without fastcrc
    _mcrf4xx = None  # type: ignore[assignment]


def crc16_mcrf4xx(data: bytes, crc_extra: int) -> int:
    """The X.25 (MCRF4XX) checksum MAVLink uses, over ``data`` then the CRC_EXTRA byte."""
    if _mcrf4xx is not None:
        crc: int = _mcrf4xx(data + _EXTRA[crc_extra], 0xFFFF)
        return crc
    crc = 0xFFFF
    for byte in data + _EXTRA[crc_extra]:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def frame_v2(
    msgid: int,
    crc_extra: int,
    payload: bytes,
    seq: int,
    system_id: int,
    component_id: int,
    signing: tuple[bytes, int, int] | None = None,
) -> bytes:
    """One MAVLink 2 frame; ``signing`` = (32-byte key, link id, timestamp) signs it."""
    # MAVLink 2 strips trailing zero bytes of the payload (keeping at least one).
    body = payload.rstrip(b"\x00") or payload[:1]
    header = _HEADER.pack(
        0xFD,
        len(body),
        _INCOMPAT_SIGNED if signing is not None else 0,
        0,
        seq & 0xFF,
        system_id,
        component_id,
        msgid & 0xFFFF,
        msgid >> 16,
    )
    framed = header + body
    framed += _CRC.pack(crc16_mcrf4xx(framed[1:], crc_extra))
    if signing is None:
        return framed
    key, link_id, timestamp = signing
    tail = bytes((link_id,)) + timestamp.to_bytes(6, "little")
    return framed + tail + hashlib.sha256(key + framed + tail).digest()[:6]


def frame_payload(frame: bytes, size: int) -> bytes:
    """The payload of one MAVLink 1 or 2 frame, zero-padded to at least ``size`` bytes.

    MAVLink 2 drops trailing zero bytes, and extension fields that a dialect does not
    know are not decoded by it (pymavlink's bundled common.xml lacks TIMESYNC's
    target_system/target_component): read them from here.
    """
    header = 10 if frame[0] == 0xFD else 6
    return bytes(frame[header : header + frame[1]]).ljust(size, b"\x00")


def signature_matches(key: bytes | None, frame: bytes | bytearray) -> bool:
    """Whether ``frame`` is a signed MAVLink 2 frame whose signature is right for ``key``.

    The signature only: the timestamp's order on its stream is the parser's to judge, and
    only after this holds (pymavlink records a stream's timestamp before it compares the
    signature, so a forged frame could otherwise move the stream past every genuine one).
    """
    if key is None or len(frame) < 25 or frame[0] != 0xFD or not frame[2] & _INCOMPAT_SIGNED:
        return False
    digest = hashlib.sha256(key + bytes(frame[:-6])).digest()[:6]
    return hmac.compare_digest(digest, bytes(frame[-6:]))
