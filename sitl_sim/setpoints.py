"""What an external setpoint asks of a vehicle, decoded as PX4 and ArduPilot decode it.

Owns the reading of SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT:
which targets are for this vehicle, which coordinate frames are taken, which fields
type_mask selects, and what an unusable setpoint does. The state machine in
``autopilot.py`` applies the result. Sources (docs/sitl.md has the parity table):

- PX4 ``src/modules/mavlink/mavlink_receiver.cpp``,
  ``handle_message_set_position_target_local_ned`` / ``_global_int``: LOCAL_NED and
  BODY_NED only (BODY_NED: velocity rotated by yaw, vz as given, no position); fields
  per axis, NaN counting as ignored; accepted when a position, velocity or acceleration
  is left; the FORCE bit with an acceleration rejects it; GLOBAL_INT frames 5, 6 and 11,
  its position used only when all three of x/y/z are; anything else is dropped silently
  (and does not count as the offboard signal);
- ArduPilot ``ArduCopter/GCS_Mavlink.cpp``, the same two handlers, and
  ``mode_guided.cpp``: LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED (offsets
  and body frames from the current position, body frames rotated by yaw, body-frame yaw
  relative to the heading); a field group is ignored when any of its bits is; position +
  velocity (+ acceleration), velocity (+ acceleration), acceleration alone or position
  alone; any other combination, frame, or a velocity that is not finite or above
  1000 m/s stops the vehicle; the FORCE bit with an acceleration is dropped.

Both accept a target_system of 0 or their own, and a target_component of 0 or their
own (ArduPilot through MAVLink_routing::check_and_forward).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Decision", "Setpoint", "decode_global", "decode_local"]

FloatArray = NDArray[np.float64]

LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED = 1, 7, 8, 9
GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT_INT = 5, 6, 11
_POS_BITS, _VEL_BITS, _ACC_BITS = (0, 1, 2), (3, 4, 5), (6, 7, 8)
FORCE_BIT = 1 << 9
YAW_IGNORE, YAW_RATE_IGNORE = 1 << 10, 1 << 11
ARDUPILOT_MAX_SPEED_M_S = 1000.0  # GCS_MAVLINK_Copter: a faster velocity stops the vehicle
# Beyond these a setpoint is garbage in this simulator (neither autopilot checks them).
MAX_SPEED_M_S = 100.0
MAX_ACCEL_M_S2 = 100.0
MAX_RANGE_M = 100_000.0


@dataclass(frozen=True)
class Setpoint:
    """World-frame NED targets, NaN on the axes a setpoint leaves alone; yaw in radians."""

    pos: FloatArray
    vel: FloatArray
    acc: FloatArray
    yaw: float | None
    yaw_rate: float | None


@dataclass(frozen=True)
class Decision:
    """The outcome of one setpoint: use ``setpoint``, or drop it (``stop``: and hold still)."""

    setpoint: Setpoint | None
    stop: bool = False
    reason: str = ""


_NAN = math.nan
Vec3 = tuple[float, float, float]
_NAN3: Vec3 = (_NAN, _NAN, _NAN)


def _bits(mask: int, bits: tuple[int, int, int]) -> NDArray[np.bool_]:
    return np.array([not mask & (1 << b) for b in bits])


def _axes(mask: int, bits: tuple[int, int, int], v: Vec3) -> Vec3:
    """The fields type_mask keeps, NaN for the others (and for NaN given)."""
    return (v[0] if not mask & (1 << bits[0]) else _NAN, v[1] if not mask & (1 << bits[1]) else _NAN,
            v[2] if not mask & (1 << bits[2]) else _NAN)  # fmt: skip


def _group(mask: int, bits: tuple[int, int, int]) -> bool:
    """ArduPilot: a group is used only if none of its bits is set."""
    return not mask & ((1 << bits[0]) | (1 << bits[1]) | (1 << bits[2]))


def _finite3(v: Vec3) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


def _any3(v: Vec3) -> bool:
    return not (math.isnan(v[0]) and math.isnan(v[1]) and math.isnan(v[2]))


def _rotate_yaw3(v: Vec3, yaw: float) -> Vec3:
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


def _angle(x: float) -> float:
    return (x + math.pi) % (2.0 * math.pi) - math.pi


def _yaw(mask: int, yaw: float, yaw_rate: float, heading: float, relative: bool
         ) -> tuple[float | None, float | None]:  # fmt: skip
    use_yaw = not mask & YAW_IGNORE and math.isfinite(yaw)
    use_rate = not mask & YAW_RATE_IGNORE and math.isfinite(yaw_rate)
    y = (_angle(heading + yaw) if relative else _angle(yaw)) if use_yaw else None
    return y, (float(yaw_rate) if use_rate and not (relative and use_yaw) else None)


def _within(v: Vec3, ref: Vec3, limit: float) -> bool:
    """Each finite component within ``limit`` of ``ref``; no infinities."""
    return all(not (math.isinf(x) or (x == x and abs(x - r) > limit)) for x, r in zip(v, ref, strict=True))


def _made(pos: Vec3, vel: Vec3, acc: Vec3, yaw: float | None, rate: float | None, here: Vec3) -> Decision:
    zero: Vec3 = (0.0, 0.0, 0.0)
    if not (
        _within(pos, here, MAX_RANGE_M)
        and _within(vel, zero, MAX_SPEED_M_S)
        and _within(acc, zero, MAX_ACCEL_M_S2)
    ):
        return Decision(None, reason="out of range")
    return Decision(Setpoint(np.array(pos), np.array(vel), np.array(acc), yaw, rate))


def _world(f: Callable[[FloatArray], FloatArray], v: Vec3) -> Vec3:
    """``f`` (a local -> world map) of the finite components, NaN kept where given."""
    out = f(np.array([0.0 if x != x else x for x in v]))
    return (float(out[0]) if v[0] == v[0] else _NAN, float(out[1]) if v[1] == v[1] else _NAN,
            float(out[2]) if v[2] == v[2] else _NAN)  # fmt: skip


def decode_local(
    px4: bool,
    msg: object,
    here: FloatArray,
    heading: float,
    world_from_local: Callable[[FloatArray], FloatArray],
    world_velocity_from_local: Callable[[FloatArray], FloatArray],
) -> Decision:
    """SET_POSITION_TARGET_LOCAL_NED for a vehicle at ``here`` (world NED) heading ``heading``.

    Plain floats rather than numpy on this path: every vehicle decodes one per setpoint."""
    m: Any = msg
    mask, frame = int(m.type_mask), int(m.coordinate_frame)
    raw_pos: Vec3 = (float(m.x), float(m.y), float(m.z))
    raw_vel: Vec3 = (float(m.vx), float(m.vy), float(m.vz))
    raw_acc: Vec3 = (float(m.afx), float(m.afy), float(m.afz))
    yaw_in, rate_in = float(m.yaw), float(m.yaw_rate)
    here3: Vec3 = (float(here[0]), float(here[1]), float(here[2]))
    if px4:
        if frame not in (LOCAL_NED, BODY_NED):
            return Decision(None, reason=f"frame {frame} unsupported")
        pos, vel, acc = (
            _axes(mask, _POS_BITS, raw_pos),
            _axes(mask, _VEL_BITS, raw_vel),
            _axes(mask, _ACC_BITS, raw_acc),
        )
        if frame == BODY_NED:
            pos = _NAN3  # PX4 takes no position in the body frame
            vel = _rotate_yaw3(vel, heading) if _finite3(vel) else _NAN3
            acc = _rotate_yaw3(acc, heading) if _finite3(acc) else _NAN3
        else:
            if _any3(pos):
                pos = _world(world_from_local, pos)
            if _any3(vel):
                vel = _world(world_velocity_from_local, vel)
        if _any3(acc) and mask & FORCE_BIT:
            return Decision(None, reason="force not supported")
        if not (_any3(pos) or _any3(vel) or _any3(acc)):
            return Decision(None, reason="invalid: no position, velocity or acceleration")
        yaw, rate = _yaw(mask, yaw_in, rate_in, heading, relative=False)
        return _made(pos, vel, acc, yaw, rate, here3)
    # ArduPilot: whole groups
    if frame not in (LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED):
        return Decision(None, stop=True, reason=f"frame {frame} unsupported")
    has_p, has_v, has_a = _group(mask, _POS_BITS), _group(mask, _VEL_BITS), _group(mask, _ACC_BITS)
    if has_a and mask & FORCE_BIT:
        return Decision(None, reason="force not supported")
    if not (has_p or has_v or has_a) or (has_p and has_a and not has_v):
        return Decision(None, stop=True, reason="type_mask combination unsupported")
    if has_v and (not _finite3(raw_vel) or max(abs(x) for x in raw_vel) > ARDUPILOT_MAX_SPEED_M_S):
        return Decision(None, stop=True, reason="velocity not usable")
    body = frame in (BODY_NED, BODY_OFFSET_NED)
    pos, vel, acc = _NAN3, _NAN3, _NAN3
    if has_p:
        if frame == LOCAL_NED:
            pos = _world(world_from_local, raw_pos)
        else:
            off = _rotate_yaw3(raw_pos, heading) if body else raw_pos
            pos = (here3[0] + off[0], here3[1] + off[1], here3[2] + off[2])
    if has_v:
        vel = _rotate_yaw3(raw_vel, heading) if body else _world(world_velocity_from_local, raw_vel)
    if has_a:
        acc = _rotate_yaw3(raw_acc, heading) if body else raw_acc
    yaw, rate = _yaw(mask, yaw_in, rate_in, heading, relative=body)
    return _made(pos, vel, acc, yaw, rate, here3)


def decode_global(
    px4: bool,
    msg: object,
    here: FloatArray,
    heading: float,
    world_from_geodetic: Callable[[float, float, float], FloatArray],
    home_alt_amsl_m: float,
) -> Decision:
    """SET_POSITION_TARGET_GLOBAL_INT (frames 5 AMSL, 6 above home; 11 terrain, flat ground here)."""
    m = msg
    mask = int(m.type_mask)  # type: ignore[attr-defined]
    frame = int(m.coordinate_frame)  # type: ignore[attr-defined]
    lat, lon, alt = m.lat_int / 1e7, m.lon_int / 1e7, float(m.alt)  # type: ignore[attr-defined]
    raw_vel = np.array([m.vx, m.vy, m.vz], dtype=np.float64)  # type: ignore[attr-defined]
    raw_acc = np.array([m.afx, m.afy, m.afz], dtype=np.float64)  # type: ignore[attr-defined]
    nan3 = np.full(3, np.nan)
    use_p = _group(mask, _POS_BITS)  # both: the position only when all three are used
    if px4:
        vel = np.where(_bits(mask, _VEL_BITS), raw_vel, np.nan)
        acc = np.where(_bits(mask, _ACC_BITS), raw_acc, np.nan)
    else:
        vel = raw_vel if _group(mask, _VEL_BITS) else nan3
        acc = raw_acc if _group(mask, _ACC_BITS) else nan3
        if use_p and np.isfinite(vel).all():
            acc = nan3  # position + velocity: the acceleration is dropped
    pos = nan3
    if use_p:
        if frame == GLOBAL_INT:
            amsl = alt
        elif frame in (GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT_INT):
            amsl = alt + home_alt_amsl_m  # the ground is flat at home's altitude here
        else:
            return Decision(None, stop=not px4, reason=f"frame {frame} unsupported")
        if not (math.isfinite(alt) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return Decision(None, stop=not px4, reason="position not usable")
        pos = world_from_geodetic(lat, lon, amsl)
    elif px4 and frame not in (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT_INT):
        return Decision(None, reason=f"frame {frame} unsupported")
    if not px4 and np.isfinite(vel).any() and np.abs(vel).max() > ARDUPILOT_MAX_SPEED_M_S:
        return Decision(None, stop=True, reason="velocity not usable")
    if not (np.isfinite(pos).any() or np.isfinite(vel).any() or np.isfinite(acc).any()):
        return Decision(None, stop=not px4, reason="invalid: no position, velocity or acceleration")
    if px4 and np.isfinite(acc).any() and mask & FORCE_BIT:
        return Decision(None, reason="force not supported")
    yaw, rate = _yaw(mask, float(m.yaw), float(m.yaw_rate), heading, relative=False)  # type: ignore[attr-defined]

    def v3(a: FloatArray) -> Vec3:
        return float(a[0]), float(a[1]), float(a[2])

    return _made(v3(pos), v3(vel), v3(acc), yaw, rate, v3(here))
