"""Reading autopilot parameters: PARAM_REQUEST_READ out, PARAM_VALUE back, decoded per type.

The parameter protocol carries every value in the float ``PARAM_VALUE.param_value``;
how an integer gets there depends on the autopilot (mavlink.io "parameter
encoding", AUTOPILOT_VERSION capabilities):

- PX4 copies the integer's bytes into the float ("bytewise",
  MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): PX4-Autopilot
  ``src/modules/mavlink/mavlink_parameters.cpp`` ``MavlinkParametersManager::send_param``
  ``memcpy(&msg.param_value, &param_value, sizeof(int32_t))`` with MAV_PARAM_TYPE_INT32.
- ArduPilot casts the value to float ("C cast", MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST):
  ardupilot ``libraries/GCS_MAVLink/GCS_Param.cpp`` ``GCS_MAVLINK::param_io_timer``
  ``reply.value = vp->cast_to_float(reply.p_type)``, typed INT8/INT16/INT32/REAL32 by
  the AP_Int8/AP_Int16/AP_Int32/AP_Float the parameter is.

Bytewise values are decoded from the four payload bytes as received (not through a
Python float, which could alter a NaN pattern). A name that is never answered
(ArduPilot does not answer an unknown name; PX4 may send PARAM_ERROR) is left out of
the result after the retries and logged by name.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from collections.abc import Iterable
from typing import TYPE_CHECKING, Literal

from swarmctl.link.codec import MavMessage, mavlink

if TYPE_CHECKING:
    from swarmctl.link.network import Network

__all__ = ["Encoding", "decode_param_value", "encoding_for", "read_params"]

log = logging.getLogger(__name__)

Encoding = Literal["bytewise", "c_cast"]

# MAV_PARAM_TYPE -> struct format of the integer held in the first bytes of param_value.
_INT_FORMATS: dict[int, str] = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}
_ENCODINGS: dict[str, Encoding] = {"px4": "bytewise", "ardupilot": "c_cast"}
_ENCODING_OF_AUTOPILOT: dict[int, Encoding] = {
    mavlink.MAV_AUTOPILOT_PX4: "bytewise",
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "c_cast",
}


def encoding_for(autopilot: str | int | None) -> Encoding:
    """The integer encoding of an autopilot named as in a mission, or by MAV_AUTOPILOT.

    Unknown autopilots get the C cast, which is what the MAVLink guide recommends.
    """
    if isinstance(autopilot, str):
        return _ENCODINGS.get(autopilot.lower(), "c_cast")
    if autopilot is None:
        return "c_cast"
    return _ENCODING_OF_AUTOPILOT.get(autopilot, "c_cast")


def decode_param_value(raw: bytes, param_type: int, encoding: Encoding) -> float:
    """The value of a PARAM_VALUE from the four bytes of its param_value field."""
    (as_float,) = struct.unpack("<f", raw[:4])
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:  # REAL32 (and the 8-byte types, which do not fit the field anyway)
        return float(as_float)
    if encoding == "bytewise":
        size = struct.calcsize(fmt)
        (value,) = struct.unpack(fmt, raw[:size])
        return float(value)
    # C cast: the float is the value; an integer parameter is a whole number.
    return float(round(as_float)) if math.isfinite(as_float) else float(as_float)


def _raw_value(msg: MavMessage) -> bytes:
    """The four bytes of param_value as sent: offset 0 of the payload (wire order)."""
    try:
        buf = bytes(msg.get_msgbuf())
        header = 10 if buf[0] == 0xFD else 6
        raw = buf[header : header + 4]
        if len(raw) == 4:
            return raw
    except Exception:  # a message built locally has no buffer
        pass
    return struct.pack("<f", msg.param_value)


def _name_of(msg: MavMessage) -> str:
    pid = msg.param_id
    text = pid.decode("ascii", "replace") if isinstance(pid, bytes | bytearray) else str(pid)
    return text.split("\x00", 1)[0]


async def read_params(
    network: Network,
    system_id: int,
    names: Iterable[str],
    *,
    timeout_s: float = 1.0,
    retries: int = 2,
    optional: Iterable[str] = (),
    encoding: Encoding | None = None,
    autopilot: str | None = None,
) -> dict[str, float]:
    """Read parameters by name from one vehicle; ``{name: value}`` for those answered.

    Every name is requested at once (PARAM_REQUEST_READ, param_index -1); the ones
    still unanswered after ``timeout_s`` (controller time) are requested again, up to
    ``retries`` more times. ``optional`` names (ones older or newer firmware may not
    have) are requested along, but not waited for: once every one of ``names`` is in,
    they get one more ``timeout_s``. Names never answered are missing from the result
    (and logged). Integers are decoded per ``encoding``, else per ``autopilot`` ("px4"
    / "ardupilot"), else per the autopilot the vehicle's heartbeat names.
    """
    required = list(dict.fromkeys(names))
    wanted = list(dict.fromkeys([*required, *optional]))
    if not wanted:
        return {}
    for name in wanted:
        if not (0 < len(name) <= 16 and name.isascii()):
            raise ValueError(f"parameter names are 1..16 ASCII characters, got {name!r}")
    state = network.vehicle(system_id)
    if encoding is None:
        encoding = encoding_for(autopilot if autopilot is not None else state.autopilot)
    loop = asyncio.get_running_loop()
    futures: dict[str, asyncio.Future[float]] = {name: loop.create_future() for name in wanted}

    def on_value(sid: int, msg: MavMessage) -> None:
        if sid != system_id or msg.get_srcComponent() != state.component_id:
            return
        future = futures.get(_name_of(msg))
        if future is None or future.done():
            return
        try:
            future.set_result(decode_param_value(_raw_value(msg), int(msg.param_type), encoding))
        except (struct.error, ValueError, TypeError):
            log.warning("vehicle %d: undecodable PARAM_VALUE %s", system_id, _name_of(msg))

    def unanswered(among: Iterable[str]) -> list[str]:
        return [name for name in among if not futures[name].done()]

    network.param_listeners.append(on_value)
    try:
        for _attempt in range(retries + 1):
            pending = unanswered(wanted)
            if not pending:
                break
            for name in pending:
                msg = mavlink.MAVLink_param_request_read_message(
                    system_id, state.component_id, name.encode("ascii"), -1
                )
                network.send(system_id, msg)
            waiting_for_required = bool(unanswered(required))
            awaited = unanswered(required) if waiting_for_required else pending
            await asyncio.wait([futures[n] for n in awaited], timeout=network.clock.wall_s(timeout_s))
            if not unanswered(required):
                late = unanswered(wanted)
                if late and waiting_for_required:  # the optional ones get one more timeout_s
                    await asyncio.wait([futures[n] for n in late], timeout=network.clock.wall_s(timeout_s))
                break
    finally:
        network.param_listeners.remove(on_value)
        for f in futures.values():
            if not f.done():
                f.cancel()
    values = {name: f.result() for name, f in futures.items() if not f.cancelled()}
    missing = [name for name in required if name not in values]
    if missing:
        log.warning("vehicle %d: no PARAM_VALUE for %s", system_id, ", ".join(missing))
    absent = [name for name in wanted if name not in values and name not in required]
    if absent:
        log.info("vehicle %d: no PARAM_VALUE for optional %s", system_id, ", ".join(absent))
    return values
