"""Telemetry messages of one vehicle, built from the autopilot's state and the fleet's arrays.

Owns what each streamed or requested message says (HEARTBEAT, SYS_STATUS with the
bits MAVSDK reads for health, positions, home, origin, attitude, battery,
OBSTACLE_DISTANCE, AUTOPILOT_VERSION). Encoding is ``codec.Encoder``'s job; the
two hot position messages go through its dedicated packers.
"""

from __future__ import annotations

import math
import time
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
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # sitl_sim/missions.py
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | _S.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)  # only what is implemented (no MAVLink FTP)
_GRAVITY = 9.81


def sensors_present(ap: Autopilot) -> int:
    """SENSORS_PRESENT, and the geofence while one is set (present and enabled alike)."""
    fenced = ap.fs.geofence_radius_m is not None or ap.fs.geofence_max_alt_m is not None
    return int(SENSORS_PRESENT | (_S.MAV_SYS_STATUS_GEOFENCE if fenced else 0))


_SENSOR_BITS = {
    "gps": _S.MAV_SYS_STATUS_SENSOR_GPS,
    "mag": _S.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "baro": _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "accel": _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "gyro": _S.MAV_SYS_STATUS_SENSOR_3D_GYRO,
}


def sensor_health(ap: Autopilot) -> int:
    # The geofence counts as healthy unless breached, set or not (as ArduPilot reports it;
    # MAVProxy's fence module reads a cleared bit as a breach).
    health = int(SENSORS_PRESENT | (0 if ap.fence_breached else _S.MAV_SYS_STATUS_GEOFENCE))
    if ap.crashed or ap.motor_failed:
        health &= ~(_S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | _S.MAV_SYS_STATUS_PREARM_CHECK)
    bad = ap.failed_sensors if ap.gps_fixed else ap.failed_sensors | {"gps"}
    for sensor in bad:  # a failed sensor, or no GNSS fix yet: unhealthy, and not armable
        health &= ~(int(_SENSOR_BITS[sensor]) | _S.MAV_SYS_STATUS_PREARM_CHECK)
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
    h_acc_m: FloatArray  # (N,) the GNSS position error reported in GPS_RAW_INT.h_acc (1 sigma)


def _charge_state(ap: Autopilot) -> int:
    """MAV_BATTERY_CHARGE_STATE: PX4 from the remaining charge's level, ArduPilot from its
    latched failsafe (no EMERGENCY)."""
    fs, b = ap.fs, ap.battery
    if ap.profile.name == "px4":
        level = b.px4_level(fs.px4_bat_low_thr, fs.px4_bat_crit_thr, fs.px4_bat_emergen_thr)
    else:
        level = b.level
    return int(_S.MAV_BATTERY_CHARGE_STATE_OK) + level


def heartbeat(ap: Autopilot) -> Any:
    base = _S.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.armed:
        base |= _S.MAV_MODE_FLAG_SAFETY_ARMED
    if ap.crashed or ap.motor_failed:
        state = _S.MAV_STATE_EMERGENCY
    elif ap.fence_breached and ap.armed:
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
        frac = ap.battery.remaining
        return enc.encode(
            _S.MAVLink_sys_status_message(
                sensors_present(ap),
                sensors_present(ap),
                sensor_health(ap),
                200,
                ap.battery.voltage_mv,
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
        frac = ap.battery.remaining
        mv = ap.battery.voltage_mv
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
                round(frac * 100),
                charge_state=_charge_state(ap),
            )
        )
    if name == "GPS_RAW_INT":
        return enc.encode(
            _S.MAVLink_gps_raw_int_message(
                t_ms * 1000,
                _S.GPS_FIX_TYPE_3D_FIX if ap.gps_fixed else _S.GPS_FIX_TYPE_NO_FIX,
                round(snap.lat_deg[i] * 1e7),
                round(snap.lon_deg[i] * 1e7),
                round(snap.alt_m[i] * 1000),
                80,
                120,
                int(np.hypot(*snap.local_velocity[i][:2]) * 100),
                65535,
                12 if ap.gps_fixed else 0,
                h_acc=round(snap.h_acc_m[i] * 1000),
                v_acc=round(1.5 * snap.h_acc_m[i] * 1000),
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
    if name == "SYSTEM_TIME":
        return enc.encode(_S.MAVLink_system_time_message(int(time.time() * 1e6), t_ms))
    if name == "ALTITUDE":
        amsl = float(snap.alt_m[i])
        rel = amsl - float(snap.home_alt_m[i])
        local = -float(snap.local_ned_m[i][2])
        return enc.encode(_S.MAVLink_altitude_message(t_ms * 1000, amsl, amsl, local, rel, rel, rel))
    if name == "ODOMETRY":
        # PX4 streams/ODOMETRY.hpp: the estimate in LOCAL_NED, velocity in the body frame (FRD).
        p = snap.local_ned_m[i]
        v = snap.local_velocity[i]
        yaw = float(ap.fleet.yaw_rad[i])
        c, sn = math.cos(yaw), math.sin(yaw)
        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        unknown = [math.nan] + [0.0] * 20  # covariance not given
        return enc.encode(
            _S.MAVLink_odometry_message(
                t_ms * 1000, _S.MAV_FRAME_LOCAL_NED, _S.MAV_FRAME_BODY_FRD,
                float(p[0]), float(p[1]), float(p[2]), q,
                c * v[0] + sn * v[1], -sn * v[0] + c * v[1], float(v[2]), 0.0, 0.0, 0.0, unknown, unknown,
                estimator_type=_S.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            )
        )  # fmt: skip
    if name == "MISSION_CURRENT":
        return enc.encode(_S.MAVLink_mission_current_message(ap.missions.current, len(ap.missions.mission())))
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
        sw = ap.profile.flight_sw_version
        encoding = (
            _S.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if ap.profile.param_bytewise
            else _S.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        return enc.encode(
            _S.MAVLink_autopilot_version_message(
                CAPABILITIES | encoding,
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


class HotRows:
    """Per-tick field rows of the high-rate messages, computed vectorised for all vehicles.

    Turning numpy rows into Python numbers is the expensive part at 250 vehicles x 50 Hz,
    so it happens once per tick here and the per-vehicle work is one struct pack.
    """

    def __init__(self, snap: Snapshot, yaw_rad: FloatArray, max_range_m: float) -> None:
        self.snap = snap
        self.yaw_rad = yaw_rad
        self.max_cm = int(max_range_m * 100)
        self._lpn: list[list[float]] | None = None
        self._gpi: list[list[int]] | None = None
        self._att: list[list[float]] | None = None
        self._obs: list[list[int]] | None = None

    @property
    def local_position_ned(self) -> list[list[float]]:
        if self._lpn is None:
            self._lpn = np.hstack([self.snap.local_ned_m, self.snap.local_velocity]).tolist()
        return self._lpn

    @property
    def global_position_int(self) -> list[list[int]]:
        if self._gpi is None:
            s = self.snap
            vel_cm = np.clip(np.rint(s.local_velocity * 100.0), -32768, 32767)
            hdg = np.rint(np.degrees(self.yaw_rad) % 360.0 * 100.0) % 36000
            cols = np.column_stack(
                [
                    np.rint(s.lat_deg * 1e7),
                    np.rint(s.lon_deg * 1e7),
                    np.rint(s.alt_m * 1000.0),
                    np.rint((s.alt_m - s.home_alt_m) * 1000.0),
                    vel_cm,
                    hdg,
                ]
            )
            self._gpi = cols.astype(np.int64).tolist()
        return self._gpi

    @property
    def attitude(self) -> list[list[float]]:
        if self._att is None:
            a = self.snap.accel_ned
            c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
            forward = c * a[:, 0] + s * a[:, 1]
            right = -s * a[:, 0] + c * a[:, 1]
            # A multicopter tilts into its acceleration: small-angle attitude from it.
            roll = np.arctan2(right, _GRAVITY)
            pitch = -np.arctan2(forward, _GRAVITY)
            yaw = (self.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            self._att = np.column_stack([roll, pitch, yaw]).tolist()
        return self._att

    @property
    def obstacle_distance(self) -> list[list[int]]:
        if self._obs is None:
            n = self.snap.local_ned_m.shape[0]
            r = self.snap.ranges_m
            if r is None:
                self._obs = [[self.max_cm + 1] * 72] * n
            else:
                cm = np.where(np.isfinite(r), np.clip(np.rint(r * 100.0), 1, self.max_cm), self.max_cm + 1)
                self._obs = cm.astype(np.int64).tolist()
        return self._obs

    def frame(self, name: str, i: int, enc: Encoder) -> bytes | None:
        """The framed hot message, or None if ``name`` is not one of them."""
        t_ms = self.snap.time_boot_ms
        if name == "LOCAL_POSITION_NED":
            return enc.local_position_ned(t_ms, *self.local_position_ned[i])
        if name == "GLOBAL_POSITION_INT":
            return enc.global_position_int(t_ms, *self.global_position_int[i])
        if name == "ATTITUDE":
            return enc.attitude(t_ms, *self.attitude[i])
        if name == "OBSTACLE_DISTANCE":
            # max_distance + 1 in a sector means "nothing within range" there.
            return enc.obstacle_distance(
                t_ms * 1000,
                self.obstacle_distance[i],
                10,
                self.max_cm,
                _S.MAV_DISTANCE_SENSOR_LASER,
                5.0,
                _S.MAV_FRAME_LOCAL_NED,
            )
        return None
