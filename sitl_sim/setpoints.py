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

    @property
    def velocity_only(self) -> bool:
        return bool(np.isfinite(self.vel).any() and not np.isfinite(self.pos).any())


@dataclass(frozen=True)
class Decision:
    """The outcome of one setpoint: use ``setpoint``, or drop it (``stop``: and hold still)."""

    setpoint: Setpoint | None
    stop: bool = False
    reason: str = ""


def _bits(mask: int, bits: tuple[int, int, int]) -> NDArray[np.bool_]:
    return np.array([not mask & (1 << b) for b in bits])


def _rotate_yaw(v: FloatArray, yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _angle(x: float) -> float:
    return (x + math.pi) % (2.0 * math.pi) - math.pi


def _yaw(mask: int, yaw: float, yaw_rate: float, heading: float, relative: bool
         ) -> tuple[float | None, float | None]:  # fmt: skip
    use_yaw = not mask & YAW_IGNORE and math.isfinite(yaw)
    use_rate = not mask & YAW_RATE_IGNORE and math.isfinite(yaw_rate)
    y = (_angle(heading + yaw) if relative else _angle(yaw)) if use_yaw else None
    return y, (float(yaw_rate) if use_rate and not (relative and use_yaw) else None)


def _sane(sp: Setpoint, here: FloatArray) -> bool:
    pos_ok = np.all(np.abs(np.where(np.isfinite(sp.pos), sp.pos - here, 0.0)) <= MAX_RANGE_M)
    vel_ok = np.all(np.abs(np.where(np.isfinite(sp.vel), sp.vel, 0.0)) <= MAX_SPEED_M_S)
    acc_ok = np.all(np.abs(np.where(np.isfinite(sp.acc), sp.acc, 0.0)) <= MAX_ACCEL_M_S2)
    return bool(pos_ok and vel_ok and acc_ok and not np.isinf(np.r_[sp.pos, sp.vel, sp.acc]).any())


def decode_local(
    px4: bool,
    msg: object,
    here: FloatArray,
    heading: float,
    world_from_local: Callable[[FloatArray], FloatArray],
    world_velocity_from_local: Callable[[FloatArray], FloatArray],
) -> Decision:
    """SET_POSITION_TARGET_LOCAL_NED for a vehicle at ``here`` (world NED) heading ``heading``."""
    m = msg
    mask = int(m.type_mask)  # type: ignore[attr-defined]
    frame = int(m.coordinate_frame)  # type: ignore[attr-defined]
    raw_pos = np.array([m.x, m.y, m.z], dtype=np.float64)  # type: ignore[attr-defined]
    raw_vel = np.array([m.vx, m.vy, m.vz], dtype=np.float64)  # type: ignore[attr-defined]
    raw_acc = np.array([m.afx, m.afy, m.afz], dtype=np.float64)  # type: ignore[attr-defined]
    yaw_in, rate_in = float(m.yaw), float(m.yaw_rate)  # type: ignore[attr-defined]
    nan3 = np.full(3, np.nan)
    if px4:
        if frame not in (LOCAL_NED, BODY_NED):
            return Decision(None, reason=f"frame {frame} unsupported")
        use_p, use_v, use_a = _bits(mask, _POS_BITS), _bits(mask, _VEL_BITS), _bits(mask, _ACC_BITS)
        pos = np.where(use_p, raw_pos, np.nan)
        vel = np.where(use_v, raw_vel, np.nan)
        acc = np.where(use_a, raw_acc, np.nan)
        if frame == BODY_NED:
            pos = nan3  # PX4 takes no position in the body frame
            vel = _rotate_yaw(vel, heading) if use_v.all() else nan3
            acc = _rotate_yaw(acc, heading) if use_a.all() else nan3
        else:
            pos = np.where(np.isfinite(pos), world_from_local(np.nan_to_num(pos)), np.nan)
            vel = np.where(np.isfinite(vel), world_velocity_from_local(np.nan_to_num(vel)), np.nan)
        if np.isfinite(acc).any() and mask & FORCE_BIT:
            return Decision(None, reason="force not supported")
        if not (np.isfinite(pos).any() or np.isfinite(vel).any() or np.isfinite(acc).any()):
            return Decision(None, reason="invalid: no position, velocity or acceleration")
        yaw, rate = _yaw(mask, yaw_in, rate_in, heading, relative=False)
        sp = Setpoint(pos, vel, acc, yaw, rate)
        return Decision(sp) if _sane(sp, here) else Decision(None, reason="out of range")
    # ArduPilot: whole groups
    if frame not in (LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED):
        return Decision(None, stop=True, reason=f"frame {frame} unsupported")
    has_p = bool(_bits(mask, _POS_BITS).all())
    has_v = bool(_bits(mask, _VEL_BITS).all())
    has_a = bool(_bits(mask, _ACC_BITS).all())
    if has_a and mask & FORCE_BIT:
        return Decision(None, reason="force not supported")
    if not (has_p or has_v or has_a) or (has_p and has_a and not has_v):
        return Decision(None, stop=True, reason="type_mask combination unsupported")
    if has_v and (not np.isfinite(raw_vel).all() or np.abs(raw_vel).max() > ARDUPILOT_MAX_SPEED_M_S):
        return Decision(None, stop=True, reason="velocity not usable")
    body = frame in (BODY_NED, BODY_OFFSET_NED)
    pos, vel, acc = nan3, nan3, nan3
    if has_p:
        if frame == LOCAL_NED:
            pos = world_from_local(raw_pos)
        else:
            pos = here + (_rotate_yaw(raw_pos, heading) if body else raw_pos)
    if has_v:
        vel = _rotate_yaw(raw_vel, heading) if body else world_velocity_from_local(raw_vel)
    if has_a:
        acc = _rotate_yaw(raw_acc, heading) if body else raw_acc
    yaw, rate = _yaw(mask, yaw_in, rate_in, heading, relative=body)
    sp = Setpoint(pos, vel, acc, yaw, rate)
    return Decision(sp) if _sane(sp, here) else Decision(None, reason="out of range")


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
    if px4:
        use_p = bool(_bits(mask, _POS_BITS).all())  # all three or none
        vel = np.where(_bits(mask, _VEL_BITS), raw_vel, np.nan)
        acc = np.where(_bits(mask, _ACC_BITS), raw_acc, np.nan)
    else:
        use_p = bool(_bits(mask, _POS_BITS).all())
        vel = raw_vel if _bits(mask, _VEL_BITS).all() else nan3
        acc = raw_acc if _bits(mask, _ACC_BITS).all() else nan3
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
    sp = Setpoint(pos, vel, acc, yaw, rate)
    return Decision(sp) if _sane(sp, here) else Decision(None, reason="out of range")
