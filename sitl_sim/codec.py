"""MAVLink 2 wire format for the SITL: framing, sequence numbers, signing, decoding.

Owns the bytes. Outgoing frames are built here, on swarmctl.link.framing (header,
payload with trailing zeros stripped, CRC with CRC_EXTRA, optional signature),
because pymavlink's generic ``pack`` costs several times more per message and a
250-vehicle fleet sends tens of thousands of messages a second; the hot
telemetry messages have dedicated packers. Incoming bytes are decoded by pymavlink's parser, which also
checks CRCs and signatures. No sockets here.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterable
from typing import Any, ClassVar

from pymavlink.dialects.v20 import common as mavlink

from swarmctl.link.framing import SIGNING_EPOCH_UNIX_S, frame_payload, frame_v2, signature_matches

__all__ = ["Decoder", "Encoder", "Timesync", "mavlink", "payload_of", "signing_timestamp", "timesync_target"]

_LOCAL_POSITION_NED = struct.Struct("<Iffffff")
_GLOBAL_POSITION_INT = struct.Struct("<IiiiihhhH")
_ATTITUDE = struct.Struct("<Iffffff")
_OBSTACLE_DISTANCE = struct.Struct("<Q72HHHBBffB")
_TIMESYNC = struct.Struct("<qqBB")


class Timesync(mavlink.MAVLink_timesync_message):  # type: ignore[misc]
    """TIMESYNC with the target fields of the current common.xml (MAVLink 2 extensions),
    which pymavlink's bundled dialect lacks; framed by :meth:`Encoder.encode` like any message."""

    ordered_fieldnames: ClassVar[list[str]] = ["tc1", "ts1", "target_system", "target_component"]
    unpacker = _TIMESYNC

    def __init__(self, tc1: int, ts1: int, target_system: int = 0, target_component: int = 0) -> None:
        super().__init__(tc1, ts1)
        self.target_system = target_system
        self.target_component = target_component


def timesync_target(msg: Any) -> tuple[int, int]:
    """(target_system, target_component) of a decoded TIMESYNC; (0, 0) when not sent (protocol v1)."""
    _, _, system, component = _TIMESYNC.unpack_from(frame_payload(bytes(msg.get_msgbuf()), _TIMESYNC.size))
    return int(system), int(component)


def signing_timestamp(now_unix_s: float | None = None) -> int:
    t = time.time() if now_unix_s is None else now_unix_s
    return int((t - SIGNING_EPOCH_UNIX_S) * 100_000)


def payload_of(msg: Any) -> bytes:
    """The full (untruncated) payload of a pymavlink message object, in wire order."""
    values: list[Any] = []
    for name in msg.ordered_fieldnames:
        v = getattr(msg, name)
        if isinstance(v, str):
            values.append(v.encode("utf-8"))
        elif isinstance(v, list | tuple):
            values.extend(v)
        else:
            values.append(v)
    packed: bytes = msg.unpacker.pack(*values)
    return packed


class Encoder:
    """Frames messages from one system/component; owns its sequence number and signing state."""

    def __init__(
        self, system_id: int, component_id: int = 1, signing_key: bytes | None = None, link_id: int = 0
    ) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.signing_key = signing_key
        self.link_id = link_id
        self.seq = 0
        self._last_timestamp = 0

    def frame(self, msgid: int, crc_extra: int, payload: bytes) -> bytes:
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        if self.signing_key is None:
            return frame_v2(msgid, crc_extra, payload, seq, self.system_id, self.component_id)
        # Timestamps must strictly increase on a stream, even within one 10 us tick.
        ts = max(signing_timestamp(), self._last_timestamp + 1)
        self._last_timestamp = ts
        return frame_v2(
            msgid, crc_extra, payload, seq, self.system_id, self.component_id,
            (self.signing_key, self.link_id, ts),
        )  # fmt: skip

    def encode(self, msg: Any) -> bytes:
        """Frame any pymavlink message object (not the hot path)."""
        # type(msg).id: some messages (BATTERY_STATUS, STATUSTEXT) have a field called "id".
        return self.frame(type(msg).id, msg.crc_extra, payload_of(msg))

    def local_position_ned(
        self, time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float
    ) -> bytes:
        return self.frame(32, 185, _LOCAL_POSITION_NED.pack(time_boot_ms, x, y, z, vx, vy, vz))

    def attitude(self, time_boot_ms: int, roll: float, pitch: float, yaw: float) -> bytes:
        return self.frame(30, 39, _ATTITUDE.pack(time_boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0))

    def obstacle_distance(
        self,
        time_usec: int,
        distances_cm: list[int],
        min_cm: int,
        max_cm: int,
        sensor_type: int,
        increment_deg: float,
        frame: int,
    ) -> bytes:
        return self.frame(
            330,
            23,
            _OBSTACLE_DISTANCE.pack(
                time_usec,
                *distances_cm,
                min_cm,
                max_cm,
                sensor_type,
                int(increment_deg),
                increment_deg,
                0.0,
                frame,
            ),
        )

    def global_position_int(
        self,
        time_boot_ms: int,
        lat_e7: int,
        lon_e7: int,
        alt_mm: int,
        relative_alt_mm: int,
        vx_cm_s: int,
        vy_cm_s: int,
        vz_cm_s: int,
        hdg_cdeg: int,
    ) -> bytes:
        return self.frame(
            33,
            104,
            _GLOBAL_POSITION_INT.pack(
                time_boot_ms, lat_e7, lon_e7, alt_mm, relative_alt_mm, vx_cm_s, vy_cm_s, vz_cm_s, hdg_cdeg
            ),
        )


class _CheckedMAVLink(mavlink.MAVLink):  # type: ignore[misc]
    """pymavlink's parser, but a frame's signature is checked before its timestamp is believed
    (pymavlink records a stream's timestamp first: one forged frame with a far-future
    timestamp would lock the genuine ground station out of that stream)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        if not signature_matches(self.signing.secret_key, msgbuf):
            return False
        return bool(super().check_signature(msgbuf, srcSystem, srcComponent))


class Decoder:
    """Decodes datagrams into pymavlink messages; bad data is dropped, never raised.

    With a signing key, unsigned or wrongly signed frames are rejected (counted in
    ``rejected``), as PX4 and ArduPilot do once signing is set up. Frames of message ids
    the dialect lacks are dropped (rejected on a signed link unless their signature holds).
    """

    def __init__(self, signing_key: bytes | None = None) -> None:
        self._key = signing_key
        self._mav = _CheckedMAVLink(None, srcSystem=0, srcComponent=0)
        self._mav.robust_parsing = True
        if signing_key is not None:
            self._mav.signing.secret_key = signing_key
            self._mav.signing.sign_outgoing = False
            self._mav.signing.timestamp = signing_timestamp()
        self.rejected = 0
        self.decoded = 0

    def decode(self, datagram: bytes) -> list[Any]:
        out: list[Any] = []
        try:
            msgs: Iterable[Any] | None = self._mav.parse_buffer(datagram)
        except Exception:  # pymavlink raises assorted errors on hostile input
            msgs = None
        finally:
            # A datagram is self-contained: a truncated frame must not swallow the next one.
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            self._mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs or ():
            if type(m) is mavlink.MAVLink_unknown:
                if self._key is not None and not signature_matches(self._key, m.get_msgbuf()):
                    self.rejected += 1
                continue
            if m.get_type() == "BAD_DATA":
                self.rejected += 1
                continue
            self.decoded += 1
            out.append(m)
        return out
