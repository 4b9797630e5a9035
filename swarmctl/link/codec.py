"""The MAVLink 2 codec: pymavlink (dialect ``common``) encodes and decodes; nothing else here.

The exceptions: the velocity setpoint, framed by :mod:`swarmctl.link.framing`
into the same bytes pymavlink would give (see :meth:`Encoder.velocity_setpoint`),
and TIMESYNC, whose target fields (MAVLink 2 extensions of the current
common.xml) pymavlink's bundled dialect lacks (:meth:`Encoder.timesync`,
:func:`timesync_fields`).

One :class:`Encoder` per network numbers and (optionally) signs every outgoing
packet, per :class:`Link` (one destination: what one receiver sees): each link
has its own sequence number and signing link id, and every signed frame is
stamped from the wall clock (see :meth:`Encoder.signing_timestamp`). One
:class:`Decoder` per byte source (a UDP peer or a stream) keeps that source's
partial-packet buffer. Malformed bytes become a ``bad`` count, never an
exception; frames of message ids the dialect lacks are dropped (counted bad on a
signed link unless their signature holds).
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Hashable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.framing import (
    SIGNING_EPOCH_UNIX_S,
    crc16_mcrf4xx,
    frame_payload,
    frame_v2,
    signature_matches,
)

__all__ = ["Decoder", "Encoder", "Link", "MavMessage", "mavlink", "timesync_fields"]

log = logging.getLogger(__name__)

MavMessage = Any  # pymavlink's MAVLink_message subclasses are untyped

_SETPOINT_LOCAL_NED = struct.Struct("<I11fHBBB")  # wire order of SET_POSITION_TARGET_LOCAL_NED
_SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SETPOINT_CRC_EXTRA = mavlink.MAVLink_set_position_target_local_ned_message.crc_extra
# TIMESYNC (111): tc1, ts1 (int64 ns), then the extensions target_system, target_component.
_TIMESYNC = struct.Struct("<qqBB")
_TIMESYNC_ID = mavlink.MAVLINK_MSG_ID_TIMESYNC
_TIMESYNC_CRC_EXTRA = mavlink.MAVLink_timesync_message.crc_extra  # extensions do not change it

# The signing epoch, 2015-01-01 00:00 UTC, in signing timestamp units (10 us).
_SIGNING_EPOCH_10US = int(SIGNING_EPOCH_UNIX_S) * 100_000


def _signing_timestamp() -> int:
    """The wall clock as a MAVLink signing timestamp: 10 us units since 2015-01-01 00:00 UTC.

    The epoch is pymavlink's (``mavutil.setup_signing``: ``epoch_offset = 1420070400``).
    """
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class _CheckedMAVLink(mavlink.MAVLink):  # type: ignore[misc]
    """pymavlink's codec, but a frame's signature is checked before its timestamp is believed.

    pymavlink's ``check_signature`` records a stream's timestamp before it compares the
    signature: one forged frame (right CRC, wrong signature, a far-future timestamp) would
    make every genuine frame after it on that (link id, system, component) stream "old".
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        if not signature_matches(self.signing.secret_key, msgbuf):
            return False
        return bool(super().check_signature(msgbuf, srcSystem, srcComponent))


_UNKNOWN = mavlink.MAVLink_unknown


def _make(system_id: int, component_id: int, key: bytes | None, link_id: int) -> Any:
    mav = _CheckedMAVLink(None, srcSystem=system_id, srcComponent=component_id)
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


class Link:
    """One outgoing stream (one destination): its sequence number and signing link id.

    A receiver counts loss from gaps in the sequence numbers it sees, so each
    destination gets its own counter: frames to other destinations do not show as gaps.
    """

    __slots__ = ("link_id", "seq")

    def __init__(self, link_id: int) -> None:
        self.link_id = link_id
        self.seq = 0

    def __repr__(self) -> str:
        return f"Link(link_id={self.link_id}, seq={self.seq})"


class Encoder:
    """Packs messages as the ground station (default system 255, component 190).

    Every method takes the :class:`Link` the frame goes out on (from :meth:`link`);
    without one, the encoder's default link (link id ``link_id``).
    """

    def __init__(
        self,
        system_id: int = 255,
        component_id: int = 190,
        signing_key: bytes | None = None,
        link_id: int = 0,
    ) -> None:
        self.mav: Any = _make(system_id, component_id, signing_key, link_id)
        self.system_id = system_id
        self.component_id = component_id
        self._key = signing_key
        self._links: dict[Hashable, Link] = {}
        self._next_link_id = link_id
        # The last signing timestamp sent per link id: the spec's stream is (system,
        # component, link id), and its timestamps must increase.
        self._last_timestamp = [0] * 256

    def link(self, key: Hashable = None) -> Link:
        """The link named ``key`` (any hashable, e.g. (transport, peer)), made on first use.

        Link ids count up from the constructor's ``link_id`` in order of first use
        (modulo 256: past 256 links, ids are shared, and so is their timestamp).
        """
        link = self._links.get(key)
        if link is None:
            link = self._links[key] = Link(self._next_link_id & 0xFF)
            self._next_link_id += 1
        return link

    def signing_timestamp(self, link_id: int) -> int:
        """The next signing timestamp on ``link_id``: the wall clock, but never behind the last + 1.

        MAVLink signing timestamps are 10 us units since 2015-01-01 00:00 UTC and must
        increase on each (system, component, link id) stream. Read from the wall clock
        (``time.time_ns()``) for every frame, so they follow it: a receiver rejects a
        new stream whose timestamp is over a minute behind its own clock. If the wall
        clock steps back, or one link sends more than one frame per 10 us, they go on
        counting up from the last one instead.
        """
        now = time.time_ns() // 10_000 - _SIGNING_EPOCH_10US
        last = self._last_timestamp
        ts = last[link_id] + 1
        if now > ts:
            ts = now
        last[link_id] = ts
        return ts

    def pack(self, msg: MavMessage, link: Link | None = None) -> bytes:
        if link is None:
            link = self.link()
        mav = self.mav
        # pymavlink numbers and stamps from its MAVLink object: give it this link's state.
        mav.seq = link.seq
        if self._key is not None:
            mav.signing.link_id = link.link_id
            mav.signing.timestamp = self.signing_timestamp(link.link_id)
        data: bytes = msg.pack(mav)
        # pymavlink advances the sequence only in MAVLink.send(), which writes to a file;
        # we only pack, so advance it here (receivers count loss from sequence gaps).
        link.seq = (link.seq + 1) & 0xFF
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(data)
        return data

    def velocity_setpoint(
        self,
        time_boot_ms: int,
        target_system: int,
        target_component: int,
        velocity_ned_m_s: tuple[float, float, float],
        type_mask: int,
        frame: int = mavlink.MAV_FRAME_LOCAL_NED,
        link: Link | None = None,
    ) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED with only velocity set: the control loop's hot message.

        The same bytes :meth:`pack` gives for the pymavlink message (tests compare them),
        framed directly because at 250 vehicles x 20 Hz pymavlink's generic pack was
        most of a tick. Shares the link's sequence number and signing timestamp with
        :meth:`pack`, so packets from both paths interleave on one stream.
        """
        vn, ve, vd = velocity_ned_m_s
        payload = _SETPOINT_LOCAL_NED.pack(
            time_boot_ms & 0xFFFFFFFF, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, 0.0,
            type_mask, target_system, target_component, frame,
        )  # fmt: skip
        return self._frame(_SETPOINT_ID, _SETPOINT_CRC_EXTRA, payload, link)

    def timesync(
        self,
        tc1_ns: int,
        ts1_ns: int,
        target_system: int = 0,
        target_component: int = 0,
        link: Link | None = None,
    ) -> bytes:
        """TIMESYNC with its target fields (a request: ``tc1_ns = 0``; an answer: our clock)."""
        payload = _TIMESYNC.pack(tc1_ns, ts1_ns, target_system & 0xFF, target_component & 0xFF)
        return self._frame(_TIMESYNC_ID, _TIMESYNC_CRC_EXTRA, payload, link)

    def _frame(self, msgid: int, crc_extra: int, payload: bytes, link: Link | None) -> bytes:
        if link is None:
            link = self.link()
        seq = link.seq
        link.seq = (seq + 1) & 0xFF
        signing = None
        if self._key is not None:
            signing = (self._key, link.link_id, self.signing_timestamp(link.link_id))
        data = frame_v2(msgid, crc_extra, payload, seq, self.system_id, self.component_id, signing)
        mav = self.mav
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(data)
        return data


def timesync_fields(msg: MavMessage) -> tuple[int, int, int, int]:
    """(tc1, ts1, target_system, target_component) of a decoded TIMESYNC; targets 0 when absent."""
    tc1, ts1, target_system, target_component = _TIMESYNC.unpack_from(
        frame_payload(bytes(msg.get_msgbuf()), _TIMESYNC.size)
    )
    return int(tc1), int(ts1), int(target_system), int(target_component)


def _crc_holds(data: bytes, i: int, length: int) -> bool:
    """Whether the frame at ``data[i:i+length]`` has a valid CRC for a known message id."""
    if data[i] == 0xFD:
        header, msgid = 10, data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
    else:
        header, msgid = 6, data[i + 5]
    end = i + header + data[i + 1]
    cls = mavlink.mavlink_map.get(msgid)
    if cls is None or end + 2 > i + length:
        return False
    return crc16_mcrf4xx(data[i + 1 : end], cls.crc_extra) == int.from_bytes(data[end : end + 2], "little")


def _next_start(data: bytes, start: int) -> int:
    """Index of the next MAVLink start byte at or after ``start``; len(data) if none."""
    found = [j for j in (data.find(b"\xfd", start), data.find(b"\xfe", start)) if j >= 0]
    return min(found) if found else len(data)


class Decoder:
    """Decodes bytes from one source; counts packets it had to discard."""

    def __init__(self, signing_key: bytes | None = None) -> None:
        self._mav: Any = _make(255, 190, signing_key, 0)
        self._key = signing_key
        self.bad = 0

    def _unknown_is_bad(self, msg: MavMessage) -> bool:
        """A message id the dialect lacks: pymavlink returns it undecoded, before any CRC or
        signature check, and with system id 0. It is never passed on; with a signing key it
        is a bad packet unless its signature holds (without one it may be a dialect message)."""
        return self._key is not None and not signature_matches(self._key, msg.get_msgbuf())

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
            if type(msg) is _UNKNOWN:
                if self._unknown_is_bad(msg):
                    self.bad += 1
            elif msg.get_type() == "BAD_DATA":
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
                # A frame whose CRC holds (a wrong signature, say) has sure boundaries: skip
                # it whole, or a start byte inside its signature would count it twice.
                # Otherwise the length is not to be trusted: resynchronise inside it.
                i = i + length if _crc_holds(data, i, length) else _next_start(data, i + 1)
                continue
            if type(msg) is not _UNKNOWN:
                out.append(msg)
            elif self._unknown_is_bad(msg):
                self.bad += 1
            i += length
        return out

    def reset(self) -> None:
        """Forget a partial packet (datagram sources: a packet never spans datagrams)."""
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
