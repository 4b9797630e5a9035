"""The MAVLink 2 codec: pymavlink (dialect ``common``) encodes and decodes; nothing else here.

One :class:`Encoder` per network numbers and (optionally) signs every outgoing
packet; one :class:`Decoder` per byte source (a UDP peer or a stream) keeps that
source's partial-packet buffer. Malformed bytes become a ``bad`` count, never an
exception.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["Decoder", "Encoder", "MavMessage", "mavlink"]

log = logging.getLogger(__name__)

MavMessage = Any  # pymavlink's MAVLink_message subclasses are untyped

# MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC.
_SIGNING_EPOCH_S = 1420070400


def _signing_timestamp() -> int:
    return int((time.time() - _SIGNING_EPOCH_S) * 100_000)


def _make(system_id: int, component_id: int, key: bytes | None, link_id: int) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # bad bytes come back as MAVLink_bad_data, not exceptions
    if key is not None:
        if len(key) != 32:
            raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.timestamp = _signing_timestamp()
        mav.signing.sign_outgoing = True
        # No allow_unsigned_callback: with a key, unsigned packets are rejected.
    return mav


class Encoder:
    """Packs messages as the ground station (default system 255, component 190)."""

    def __init__(
        self,
        system_id: int = 255,
        component_id: int = 190,
        signing_key: bytes | None = None,
        link_id: int = 0,
    ) -> None:
        self.mav: Any = _make(system_id, component_id, signing_key, link_id)

    def pack(self, msg: MavMessage) -> bytes:
        data: bytes = msg.pack(self.mav)
        return data


def _next_start(data: bytes, start: int) -> int:
    """Index of the next MAVLink start byte at or after ``start``; len(data) if none."""
    found = [j for j in (data.find(b"\xfd", start), data.find(b"\xfe", start)) if j >= 0]
    return min(found) if found else len(data)


class Decoder:
    """Decodes bytes from one source; counts packets it had to discard."""

    def __init__(self, signing_key: bytes | None = None) -> None:
        self._mav: Any = _make(255, 190, signing_key, 0)
        self.bad = 0

    def feed(self, data: bytes) -> list[MavMessage]:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception as err:  # pymavlink raises odd types on garbage; never let it out
            log.debug("discarding undecodable bytes: %s", err)
            self.bad += 1
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            return []
        good: list[MavMessage] = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
            else:
                good.append(msg)
        return good

    def feed_datagram(self, data: bytes) -> list[MavMessage]:
        """Decode one datagram: whole packets back to back, none continued in the next.

        Framing here (MAVLink 2 length + signature flag, MAVLink 1 length) and
        ``decode`` per packet (CRC, CRC_EXTRA, signature, fields: pymavlink) skip the
        byte-at-a-time parser, which cost a third of the receive path at 250 vehicles.
        Garbage resynchronises at the next start byte; a torn packet is counted bad.
        """
        out: list[MavMessage] = []
        mav = self._mav
        i, n = 0, len(data)
        while i < n:
            magic = data[i]
            if magic == 0xFD and i + 3 <= n:
                length = data[i + 1] + 12 + (13 if data[i + 2] & 1 else 0)
            elif magic == 0xFE and i + 2 <= n:
                length = data[i + 1] + 8
            else:
                self.bad += 1
                i = _next_start(data, i + 1)
                continue
            if i + length > n:
                self.bad += 1
                break
            try:
                msg = mav.decode(bytearray(data[i : i + length]))
            except Exception:  # bad CRC, bad signature, unpack error: one bad packet
                self.bad += 1
                i = _next_start(data, i + 1)  # resynchronise inside the rejected bytes
                continue
            out.append(msg)
            i += length
        return out

    def reset(self) -> None:
        """Forget a partial packet (datagram sources: a packet never spans datagrams)."""
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
