"""Telemetry messages of one vehicle, built from the autopilot's state and the fleet's arrays.

Owns what each streamed or requested message says (HEARTBEAT, SYS_STATUS with the
bits MAVSDK reads for health, positions, home, origin, attitude, battery,
OBSTACLE_DISTANCE, AUTOPILOT_VERSION). Encoding is ``codec.Encoder``'s job; the
two hot position messages go through its dedicated packers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_sim.autopilot import Autopilot, LandedState
from sitl_sim.codec import Encoder, mavlink

__all__ = ["SENSORS_PRESENT", "LandedState", "Snapshot", "build_message", "heartbeat", "sensor_health"]

FloatArray = NDArray[np.float64]

_S = mavlink
# What a healthy quadcopter reports as present, enabled and healthy.
SENSORS_PRESENT = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    _S.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _S.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _S.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
_FULL_MV = 16800  # 4S LiPo, full
_EMPTY_MV = 13200
_FLIGHT_TIME_S = 1800.0  # battery lasts half an hour of armed time
_GRAVITY = 9.81


def sensor_health(ap: Autopilot) -> int:
    health: int = SENSORS_PRESENT
    if ap.crashed or ap.motor_failed:
        health &= ~(_S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _S.MAV_SYS_STATUS_PREARM_CHECK)
    return health


@dataclass
class Snapshot:
    """Per-tick arrays shared by every vehicle's messages (computed once, vectorised)."""

    time_boot_ms: int
    local_ned_m: FloatArray  # (N, 3) as each vehicle reports (own origin, with GPS noise)
    local_velocity: FloatArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    alt_m: FloatArray
    home_alt_m: FloatArray  # (N,) AMSL of each vehicle's home
    accel_ned: FloatArray
    ranges_m: FloatArray | None  # (N, 72) or None


def _battery_fraction(ap: Autopilot) -> float:
    return max(0.0, 1.0 - ap.battery_used_s / _FLIGHT_TIME_S)


def heartbeat(ap: Autopilot) -> Any:
    base = _S.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.armed:
        base |= _S.MAV_MODE_FLAG_SAFETY_ARMED
    if ap.crashed or ap.motor_failed:
        state = _S.MAV_STATE_EMERGENCY
    elif ap.fence_breached or (ap.setpoint_timed_out and ap.armed):
        state = _S.MAV_STATE_CRITICAL
    elif ap.armed:
        state = _S.MAV_STATE_ACTIVE
    else:
        state = _S.MAV_STATE_STANDBY
    return _S.MAVLink_heartbeat_message(
        _S.MAV_TYPE_QUADROTOR, ap.profile.autopilot, base, ap.custom_mode, state, 3
    )


def build_message(
    name: str, i: int, ap: Autopilot, snap: Snapshot, enc: Encoder, max_range_m: float
) -> bytes:
    """One framed message ``name`` for vehicle ``i``."""
    t_ms = snap.time_boot_ms
    if name == "LOCAL_POSITION_NED":
        p = snap.local_ned_m[i]
        v = snap.local_velocity[i]
        return enc.local_position_ned(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
    if name == "GLOBAL_POSITION_INT":
        v = snap.local_velocity[i]
        yaw = ap.fleet.yaw_rad[i]
        return enc.global_position_int(
            t_ms,
            round(snap.lat_deg[i] * 1e7),
            round(snap.lon_deg[i] * 1e7),
            round(snap.alt_m[i] * 1000),
            round((snap.alt_m[i] - snap.home_alt_m[i]) * 1000),
            _clip16(v[0] * 100),
            _clip16(v[1] * 100),
            _clip16(v[2] * 100),
            int(math.degrees(yaw) % 360.0 * 100) % 36000,
        )
    if name == "HEARTBEAT":
        return enc.encode(heartbeat(ap))
    if name == "SYS_STATUS":
        frac = _battery_fraction(ap)
        return enc.encode(
            _S.MAVLink_sys_status_message(
                SENSORS_PRESENT,
                SENSORS_PRESENT,
                sensor_health(ap),
                200,
                int(_EMPTY_MV + (_FULL_MV - _EMPTY_MV) * frac),
                1000 if ap.armed else 100,
                int(frac * 100),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )
    if name == "EXTENDED_SYS_STATE":
        return enc.encode(_S.MAVLink_extended_sys_state_message(_S.MAV_VTOL_STATE_UNDEFINED, ap.landed_state))
    if name == "ATTITUDE":
        a = snap.accel_ned[i]
        yaw = float(ap.fleet.yaw_rad[i])
        c, s = math.cos(yaw), math.sin(yaw)
        forward = c * a[0] + s * a[1]
        right = -s * a[0] + c * a[1]
        pitch = -math.atan2(forward, _GRAVITY)
        roll = math.atan2(right, _GRAVITY)
        yaw_wrapped = (yaw + math.pi) % (2 * math.pi) - math.pi
        return enc.encode(_S.MAVLink_attitude_message(t_ms, roll, pitch, yaw_wrapped, 0.0, 0.0, 0.0))
    if name == "BATTERY_STATUS":
        frac = _battery_fraction(ap)
        mv = int(_EMPTY_MV + (_FULL_MV - _EMPTY_MV) * frac)
        cells = [mv // 4] * 4 + [65535] * 6
        return enc.encode(
            _S.MAVLink_battery_status_message(
                0,
                _S.MAV_BATTERY_FUNCTION_ALL,
                _S.MAV_BATTERY_TYPE_LIPO,
                2500,
                cells,
                1000 if ap.armed else 100,
                -1,
                -1,
                int(frac * 100),
            )
        )
    if name == "GPS_RAW_INT":
        return enc.encode(
            _S.MAVLink_gps_raw_int_message(
                t_ms * 1000,
                _S.GPS_FIX_TYPE_3D_FIX,
                round(snap.lat_deg[i] * 1e7),
                round(snap.lon_deg[i] * 1e7),
                round(snap.alt_m[i] * 1000),
                80,
                120,
                int(np.hypot(*snap.local_velocity[i][:2]) * 100),
                65535,
                12,
            )
        )
    if name == "HOME_POSITION":
        home = ap.home_world
        lat, lon, alt = ap.origins.geodetic(home)
        local = ap.origins.rotation[i] @ home + ap.origins.translation[i]
        return enc.encode(
            _S.MAVLink_home_position_message(
                round(float(lat) * 1e7),
                round(float(lon) * 1e7),
                round(float(alt) * 1000),
                float(local[0]),
                float(local[1]),
                float(local[2]),
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                t_ms * 1000,
            )
        )
    if name == "GPS_GLOBAL_ORIGIN":
        o = ap.origins.origins[i]
        return enc.encode(
            _S.MAVLink_gps_global_origin_message(
                round(o.lat_deg * 1e7),
                round(o.lon_deg * 1e7),
                round(o.alt_m * 1000),
                t_ms * 1000,
            )
        )
    if name == "OBSTACLE_DISTANCE":
        max_cm = int(max_range_m * 100)
        if snap.ranges_m is None:
            dist = [max_cm + 1] * 72
        else:
            r = snap.ranges_m[i]
            # max_distance + 1 means "nothing within range" for that sector.
            dist = [max_cm + 1 if not math.isfinite(x) else max(1, min(max_cm, int(x * 100))) for x in r]
        return enc.encode(
            _S.MAVLink_obstacle_distance_message(
                t_ms * 1000,
                _S.MAV_DISTANCE_SENSOR_LASER,
                dist,
                5,
                10,
                max_cm,
                5.0,
                0.0,
                _S.MAV_FRAME_LOCAL_NED,
            )
        )
    if name == "AUTOPILOT_VERSION":
        sw = (
            (1 << 24) | (15 << 16) | (0 << 8) | 255
            if ap.profile.name == "px4"
            else (4 << 24) | (5 << 16) | 255
        )
        return enc.encode(
            _S.MAVLink_autopilot_version_message(
                CAPABILITIES,
                sw,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0x1209,
                0x5741,
                1000 + ap.system_id,
                [0] * 18,
            )
        )
    raise KeyError(name)


def _clip16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))
