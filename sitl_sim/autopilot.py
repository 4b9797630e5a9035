"""One vehicle's simulated flight controller: commands, modes, setpoints, failsafes.

Owns the state machine (arm/disarm, takeoff, land, RTL, PX4 OFFBOARD / ArduPilot
GUIDED, offboard-loss, ground-station-loss and geofence failsafes, auto-disarm)
and the reply to every command (COMMAND_ACK with PX4-like results). Flavour
numbers come from the profile in ``flavours.py``; motion goes through the
vehicle's row of the shared :class:`~sitl_sim.fleet.Fleet`. Input is decoded
pymavlink messages, output is pymavlink message objects handed to ``send``; no
sockets. Its boot clock (TIMESYNC answers) is the simulator's, injected as ``clock``:
the sim time that ``time_boot_ms`` stamps also count.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_sim.battery import Battery
from sitl_sim.codec import Timesync, mavlink, timesync_target
from sitl_sim.config import SimConfig, VehicleConfig
from sitl_sim.flavours import Behaviour, Profile, make_profile
from sitl_sim.fleet import Fleet
from sitl_sim.missions import DO_CHANGE_SPEED, GLOBAL_FRAMES, RELATIVE_FRAMES, MissionServer
from sitl_sim.origins import Origins
from sitl_sim.params import ParamStore, parse_param_id
from sitl_sim.setpoints import Decision, Setpoint, decode_global, decode_local

__all__ = ["STREAM_DEFAULTS_HZ", "Autopilot", "LandedState"]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

ACCEPTED: int = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED: int = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED: int = mavlink.MAV_RESULT_DENIED
UNSUPPORTED: int = mavlink.MAV_RESULT_UNSUPPORTED
FAILED: int = mavlink.MAV_RESULT_FAILED

# MAVLink FTP (mavlink.io/en/services/ftp.html): opcodes and the NAK errors used here.
_FTP_TERMINATE_SESSION, _FTP_RESET_SESSIONS, _FTP_ACK, _FTP_NAK = 1, 2, 128, 129
_FTP_PATH_OPCODES = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})  # list, open, create, remove, ..., CRC
_FTP_ERR_INVALID_SESSION, _FTP_ERR_FILE_NOT_FOUND = 4, 10
_PX4_ONLY_STREAMS = frozenset({"ALTITUDE", "ODOMETRY"})
_MISSION_MESSAGES = ("MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
                     "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
                     "MISSION_ACK")  # fmt: skip
MISSION_ACCEPTANCE_M = 2.0  # PX4 NAV_ACC_RAD and ArduPilot WPNAV_RADIUS defaults, when param2 gives none
FORCE_MAGIC = 21196  # ARM_DISARM param2 that forces (dis)arming, as in PX4 and ArduPilot
MAX_RANGE_M = 100_000.0


class LandedState:
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


# Streamed messages and their default rates (Hz); SET_MESSAGE_INTERVAL changes them per vehicle.
STREAM_DEFAULTS_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 2.0,
    "ATTITUDE": 10.0,
    "BATTERY_STATUS": 0.5,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5,
    "MISSION_CURRENT": 1.0,
    "GPS_GLOBAL_ORIGIN": 0.2,
    "SYSTEM_TIME": 1.0,
    "ALTITUDE": 1.0,  # PX4 only (ArduPilot does not send it)
    "ODOMETRY": 0.0,  # PX4 only, off on a ground station's link until asked for (30 Hz onboard)
    "LOCAL_POSITION_NED": -1.0,  # -1: use config.position_rate_hz
    "GLOBAL_POSITION_INT": -1.0,
    "OBSTACLE_DISTANCE": -2.0,  # -2: use config.range_sensor_rate_hz
}
MSG_IDS: dict[str, int] = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "GPS_RAW_INT": 24,
    "ATTITUDE": 30,
    "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33,
    "GPS_GLOBAL_ORIGIN": 49,
    "SYSTEM_TIME": 2,
    "ALTITUDE": 141,
    "ODOMETRY": 331,
    "BATTERY_STATUS": 147,
    "AUTOPILOT_VERSION": 148,
    "EXTENDED_SYS_STATE": 245,
    "HOME_POSITION": 242,
    "MISSION_CURRENT": 42,
    "OBSTACLE_DISTANCE": 330,
}
NAMES_BY_ID = {v: k for k, v in MSG_IDS.items()}
STREAMS: tuple[str, ...] = tuple(STREAM_DEFAULTS_HZ)
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) -> our streamed messages
DATA_STREAM_GROUPS: dict[int, tuple[str, ...]] = {
    0: (
        "SYS_STATUS",
        "GPS_RAW_INT",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "ATTITUDE",
        "EXTENDED_SYS_STATE",
        "BATTERY_STATUS",
    ),  # ALL
    2: ("SYS_STATUS", "GPS_RAW_INT", "BATTERY_STATUS"),  # EXTENDED_STATUS
    6: ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    12: ("EXTENDED_SYS_STATE",),  # EXTRA3
}
STREAM_INDEX: dict[int, int] = {MSG_IDS[name]: k for k, name in enumerate(STREAMS)}


def default_rates_hz(config: SimConfig) -> FloatArray:
    """Default rate of each entry of STREAMS for this config."""
    out = []
    for name in STREAMS:
        hz = STREAM_DEFAULTS_HZ[name]
        if hz == -1.0:
            hz = config.position_rate_hz
        elif hz == -2.0:
            hz = config.range_sensor_rate_hz
        out.append(hz)
    return np.array(out)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Autopilot:
    """The flight controller of vehicle ``index``; ``send`` delivers its replies and events."""

    def __init__(
        self,
        index: int,
        vehicle: VehicleConfig,
        config: SimConfig,
        fleet: Fleet,
        origins: Origins,
        send: Callable[[Any], None],
        rates_hz: FloatArray,
        next_due_s: FloatArray,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.index = index
        self.vehicle = vehicle
        self.system_id = vehicle.system_id
        self.config = config
        self.fs = config.failsafe
        self.fleet = fleet
        self.origins = origins
        self.send = send
        self.profile: Profile = make_profile(vehicle.flavour, config.failsafe)
        self.custom_mode = self.profile.boot_mode
        self.behaviour = self.profile.modes.get(self.custom_mode, Behaviour.IDLE)
        self.armed = False
        self.armed_at_s = 0.0
        self.ground_since_s = 0.0
        self.touchdown_s: float | None = None  # when a landing touched down (the land detector's clock)
        self.failed_sensors: set[str] = set()  # sensor_failure faults (config.SENSORS)
        self.landed_state = LandedState.ON_GROUND
        self.home_world = np.array(vehicle.start_ned_m, dtype=np.float64)
        self.takeoff_target_down = 0.0
        self.rtl_phase = 0
        self.fence_breached = False
        self.motor_failed = False
        self.link_silent = False
        self.crash_reported = False
        self.battery = Battery(config.battery_flight_time_s, config.failsafe.ardupilot_batt_capacity_mah)
        self.battery_due: tuple[float, Behaviour] | None = None  # PX4: the action after COM_FAIL_ACT_T
        self.rtl_down = 0.0
        self.setpoint: Setpoint | None = None  # the last one taken
        # Setpoint stream bookkeeping (PX4 wants a stream before OFFBOARD, both time out).
        self.last_setpoint_s = -math.inf
        self.stream_start_s = -math.inf
        self.setpoint_is_velocity = False
        self.setpoint_timed_out = False
        self.rejected_setpoints = 0
        # Ground-station heartbeats: sim time last heard (None: never), whether the link
        # counts as lost, whether the loss failsafe acted, and PX4's delayed action
        # (due time, action) after COM_FAIL_ACT_T in Hold.
        self.gcs_heard_s: float | None = None
        self.gcs_lost = False
        self.gcs_loss_acted = False
        self.gcs_loss_due: tuple[float, Behaviour] | None = None
        # In HOLD/LAND/RTL because OFFBOARD lost its setpoints (PX4 still "means" OFFBOARD).
        self.after_setpoint_loss = False
        self.now_s = 0.0
        # The vehicle's boot clock (sim s), read between steps; the step time when not given.
        self.clock: Callable[[], float] = clock or (lambda: self.now_s)
        # Views into the simulator's (N, len(STREAMS)) schedule arrays.
        self.rates_hz = rates_hz
        if vehicle.flavour != "px4":
            rates_hz[STREAMS.index("ALTITUDE")] = 0.0
        self.next_due_s = next_due_s
        self.requested_once: list[int] = []
        self.cruise_speed_m_s = self.fs.cruise_speed_m_s
        fleet.hold_here(index)
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode_msg,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_setpoint_global,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "PARAM_REQUEST_LIST": self._on_param_list,
            "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_SET": self._on_param_set,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            **dict.fromkeys(_MISSION_MESSAGES, self._on_mission),
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }
        kept = None if config.param_dir is None else config.param_dir / f"vehicle{vehicle.system_id}.parm"
        self.params = ParamStore(vehicle.flavour, vehicle.system_id, config.failsafe, kept)
        for warning in self.params.load_warnings:
            log.warning("sitl_sim: %s", warning)
        self.flavour = vehicle.flavour
        self.missions = MissionServer(
            self.send, vehicle.flavour == "px4", self._home_geodetic, self._mission_changed
        )
        self.mission_arrived_s: float | None = None  # when the current item's position was reached
        self.mission_landing = False  # the current NAV_LAND item is descending
        if self.params.failsafe is not config.failsafe:
            self._apply_params()  # values kept from an earlier run

    # ------------------------------------------------------------------ helpers
    @property
    def mode_name(self) -> str:
        return self.profile.mode_name(self.custom_mode)

    @property
    def crashed(self) -> bool:
        return bool(self.fleet.crashed[self.index])

    def _on_ground(self) -> bool:
        # Scalar test: Fleet.on_ground builds the whole (N,) array, too slow per vehicle.
        return bool(self.fleet.position_ned_m[self.index, 2] >= -0.05)

    @property
    def position(self) -> FloatArray:
        row: FloatArray = self.fleet.position_ned_m[self.index]
        return row

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        log.info("vehicle %d: %s", self.system_id, text, extra={"system_id": self.system_id})
        self.send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _ack(self, msg: Any, result: int) -> None:
        self.send(
            mavlink.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _set_behaviour(self, behaviour: Behaviour, custom_mode: int | None = None) -> None:
        # A mode change (or disarm) clears pending failsafe actions, as PX4's
        # ClearCondition::OnModeChangeOrDisarm; failsafes set their flags after calling this.
        self.after_setpoint_loss = False
        self.gcs_loss_due = None
        self.behaviour = behaviour
        self.custom_mode = self.profile.mode_of(behaviour) if custom_mode is None else custom_mode
        i = self.index
        f = self.fleet
        f.horizontal_limit_m_s[i] = self.cruise_speed_m_s
        f.vertical_limit_m_s[i] = self.fs.climb_speed_m_s
        self.mission_landing = False
        if behaviour in (Behaviour.HOLD, Behaviour.IDLE, Behaviour.SETPOINT, Behaviour.MISSION):
            # SETPOINT starts from a hold until the next setpoint arrives.
            f.hold_here(i)
        elif behaviour is Behaviour.TAKEOFF:
            target = self.position.copy()
            target[2] = self.takeoff_target_down
            f.set_position(i, target)
        elif behaviour is Behaviour.LAND:
            self._start_land()
        elif behaviour is Behaviour.RTL:
            self.rtl_phase = 0
            self._rtl_step()

    def _start_land(self) -> None:
        i = self.index
        target = self.position.copy()
        self.fleet.set_position(i, target)
        self.fleet.target_mask[i, 2] = 0.0
        self.fleet.velocity_ff_ned_m_s[i] = (0.0, 0.0, self.fs.land_speed_m_s)

    def _rtl_altitude_down(self) -> float:
        return float(min(self.position[2], self.home_world[2] - self.fs.rtl_alt_m))

    def _rtl_step(self) -> None:
        """Advance RTL: climb, fly home, land (phases 0, 1, 2)."""
        i = self.index
        pos = self.position
        if self.rtl_phase == 0:
            self.rtl_down = self._rtl_altitude_down()
            self.fleet.set_position(i, np.array([pos[0], pos[1], self.rtl_down]))
            if abs(pos[2] - self.rtl_down) < 0.3:
                self.rtl_phase = 1
        if self.rtl_phase == 1:
            target = np.array([self.home_world[0], self.home_world[1], self.rtl_down])
            self.fleet.set_position(i, target)
            if np.hypot(*(pos[:2] - target[:2])) < 0.5:
                self.rtl_phase = 2
                self._start_land()
                self.landed_state = LandedState.LANDING

    # ------------------------------------------------------------------ input
    def handle(self, msg: Any, now_s: float) -> None:
        """One decoded message addressed (or broadcast) to this vehicle's link."""
        self.now_s = now_s
        if self.link_silent:
            return
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            # Hostile values (inf, NaN) are rejected after conversion; no warnings meanwhile.
            with np.errstate(all="ignore"):
                handler(msg)

    def _addressed(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, 1)

    def _on_heartbeat(self, msg: Any) -> None:
        # PX4 counts any MAV_TYPE_GCS heartbeat (mavlink_receiver -> Commander::dataLinkCheck);
        # ArduPilot only SYSID_MYGCS's, of any type (GCS_MAVLINK::handle_heartbeat).
        gcs_id = self.profile.gcs_system_id
        if gcs_id is None and msg.type != mavlink.MAV_TYPE_GCS:
            return
        if gcs_id is not None and msg.get_srcSystem() != gcs_id:
            return
        self.gcs_heard_s = self.now_s
        if self.gcs_lost:
            self.gcs_lost = False
            self.gcs_loss_acted = False
            self.statustext("Ground station connection regained")

    def _on_timesync(self, msg: Any) -> None:
        # A request (tc1 == 0) is answered with tc1 = the boot clock in ns and ts1 echoed:
        # PX4 src/modules/mavlink/mavlink_timesync.cpp (tc1 = hrt_absolute_time() * 1000),
        # ArduPilot libraries/GCS_MAVLink/GCS_Common.cpp handle_timesync (tc1 = receive time
        # in ns). Answers (tc1 != 0) are to requests a vehicle sends itself: none here.
        if msg.tc1 != 0:
            return
        target_system, target_component = timesync_target(msg)
        if not self._addressed(target_system, target_component):
            return
        tc1 = max(1, round(self.clock() * 1e9))
        if self.profile.timesync_answer_addressed:
            self.send(Timesync(tc1, msg.ts1, msg.get_srcSystem(), msg.get_srcComponent()))
        else:
            self.send(Timesync(tc1, msg.ts1))

    def _on_command_int(self, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            return
        # COMMAND_INT carries x/y as degE7 and z as float; only a few commands use them here.
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z])

    def _on_command_long(self, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            return
        self._command(
            msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        )

    def _command(self, msg: Any, p: list[float]) -> None:
        cmd = msg.command
        try:
            if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                result = self._cmd_arm(p)
            elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
                result = self._cmd_takeoff(p)
            elif cmd == mavlink.MAV_CMD_NAV_LAND:
                result = self._cmd_mode_behaviour(Behaviour.LAND)
            elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                result = self._cmd_mode_behaviour(Behaviour.RTL)
            elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
                result = self._cmd_set_mode(p[0], p[1], p[2])
            elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._cmd_message_interval(p[0], p[1])
            elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
                result = self._cmd_request_message(p[0])
            elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                result = self._cmd_request_message(float(MSG_IDS["AUTOPILOT_VERSION"]))
            elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                result = self._cmd_change_speed(p[1])
            elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
                result = self._cmd_get_message_interval(p[0], msg)
            elif cmd == mavlink.MAV_CMD_DO_SET_HOME:
                result = self._cmd_set_home(p)
            elif cmd == mavlink.MAV_CMD_CONDITION_YAW and self.profile.name == "ardupilot":
                result = self._cmd_condition_yaw(p)
            elif cmd == mavlink.MAV_CMD_MISSION_START:
                result = self._cmd_mission_start(p[0])
            elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
                result = ACCEPTED if _finite(p[0]) and self.missions.set_current(int(p[0])) else DENIED
            elif cmd == mavlink.MAV_CMD_DO_REPOSITION:
                result = self._cmd_reposition(p, getattr(msg, "frame", mavlink.MAV_FRAME_GLOBAL))
            else:
                result = UNSUPPORTED
        except (ValueError, OverflowError):  # int() of absurd floats
            result = DENIED
        self._ack(msg, result)

    def _cmd_arm(self, p: list[float]) -> int:
        if not _finite(p[0]):
            return DENIED
        # Unused params arrive as NaN (MAVSDK sends them so).
        force = _finite(p[1]) and int(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return ACCEPTED
            if self.crashed or self.motor_failed:
                self.statustext("Arming denied: vehicle damaged", mavlink.MAV_SEVERITY_CRITICAL)
                return DENIED
            unhealthy = sorted(self.failed_sensors | (set() if self.gps_fixed else {"gps"}))
            if unhealthy and not force:  # PX4 preflight checks, ArduPilot prearm checks
                severity = mavlink.MAV_SEVERITY_CRITICAL
                self.statustext(f"Arming denied: {', '.join(unhealthy)} not healthy", severity)
                return DENIED
            if self.behaviour in (Behaviour.LAND, Behaviour.RTL) and not force:
                self.statustext("Arming denied: mode not armable", mavlink.MAV_SEVERITY_WARNING)
                return DENIED
            if (
                self.behaviour is Behaviour.SETPOINT
                and self.profile.setpoint_stream_required
                and not self._stream_fresh()
                and not force
            ):
                return DENIED
            self.armed = True
            self.armed_at_s = self.now_s
            fs = self.fs
            self.battery.armed_now(fs.px4_bat_low_thr, fs.px4_bat_crit_thr, fs.px4_bat_emergen_thr)
            self.ground_since_s = self.now_s
            self.fleet.motors_on[self.index] = True
            if self._on_ground():
                # PX4 and ArduPilot set home where they arm.
                self.home_world = self.position.copy()
            self._set_behaviour(self.behaviour, self.custom_mode)
            self.statustext("Armed")
            return ACCEPTED
        if p[0] == 0.0:
            if not self.armed:
                return ACCEPTED
            if not self._on_ground() and not force:
                self.statustext("Disarming denied: not landed", mavlink.MAV_SEVERITY_WARNING)
                return DENIED
            self.disarm("Disarmed")
            return ACCEPTED
        return DENIED

    def disarm(self, reason: str, keep_mode: bool = False) -> None:
        self.armed = False
        self.touchdown_s = None
        if self.profile.gcs_loss_level_triggered:
            self.gcs_loss_acted = False  # PX4 clears failsafe actions on disarm
        self.fleet.motors_on[self.index] = False
        self.landed_state = LandedState.ON_GROUND if self._on_ground() else self.landed_state
        if not keep_mode and self.behaviour in (Behaviour.LAND, Behaviour.RTL, Behaviour.TAKEOFF):
            self._set_behaviour(self.profile.behaviour_after_disarm)
        self.statustext(reason)

    def _cmd_takeoff(self, p: list[float]) -> int:
        if self.crashed or self.motor_failed:
            return DENIED
        if not self.armed and self.profile.takeoff_disarmed_result != ACCEPTED:
            return self.profile.takeoff_disarmed_result
        if self.profile.takeoff_requires_setpoint_mode and self.behaviour is not Behaviour.SETPOINT:
            self.statustext("Takeoff requires GUIDED", mavlink.MAV_SEVERITY_WARNING)
            return FAILED
        if not self._on_ground():
            return self.profile.takeoff_in_air_result
        alt = self.profile.takeoff_alt_above_home_m(p[6], self._home_alt_amsl_m(), self.fs.takeoff_alt_m)
        if not (math.isfinite(alt) and 0.5 <= alt <= 1000.0):
            return DENIED
        self.takeoff_target_down = float(self.home_world[2] - alt)
        # PX4 switches to AUTO.TAKEOFF even when disarmed; the climb starts on arming.
        self._set_behaviour(Behaviour.TAKEOFF)
        if self.armed:
            self.landed_state = LandedState.TAKEOFF
            self.statustext(f"Takeoff to {alt:.1f} m")
        return ACCEPTED

    def _home_alt_amsl_m(self) -> float:
        _, _, alt = self.origins.geodetic(self.home_world)
        return float(alt)

    def _cmd_mode_behaviour(self, behaviour: Behaviour) -> int:
        if self.crashed:
            return DENIED
        if behaviour in (Behaviour.LAND, Behaviour.RTL) and (not self.armed or self._on_ground()):
            # Already down: nothing to do, as PX4 accepts a land on the ground.
            if behaviour is Behaviour.LAND:
                self._set_behaviour(Behaviour.LAND)
                return ACCEPTED
            return DENIED
        self._set_behaviour(behaviour)
        if behaviour is Behaviour.LAND:
            self.landed_state = LandedState.LANDING
        return ACCEPTED

    def _stream_fresh(self) -> bool:
        return self.now_s - self.last_setpoint_s <= self.profile.setpoint_timeout_s

    def _request_mode(self, custom_mode: int) -> int:
        behaviour = self.profile.modes.get(custom_mode)
        if behaviour is None:
            return DENIED
        if self.crashed:
            return DENIED
        if custom_mode == self.custom_mode:
            return ACCEPTED
        if behaviour is Behaviour.SETPOINT and self.profile.setpoint_stream_required:
            streamed = self.now_s - self.stream_start_s
            # PX4 OffboardChecks::checkAndReport: a setpoint younger than COM_OF_LOSS_T suffices.
            if not self._stream_fresh() or streamed < self.profile.offboard_stream_s:
                self.statustext("Switching to Offboard denied: no setpoints", mavlink.MAV_SEVERITY_WARNING)
                return TEMPORARILY_REJECTED
        if behaviour is Behaviour.TAKEOFF:
            if not self.armed:
                return TEMPORARILY_REJECTED
            self.takeoff_target_down = float(self.home_world[2] - self.fs.takeoff_alt_m)
        if behaviour in (Behaviour.LAND, Behaviour.RTL) and not self.armed:
            return DENIED
        if behaviour is Behaviour.MISSION:
            refusal = self._mission_refusal()
            if refusal is not None:
                return refusal
        self._set_behaviour(behaviour, custom_mode)
        if behaviour is Behaviour.MISSION:
            self._mission_begin()
        if behaviour is Behaviour.SETPOINT:
            self.setpoint_timed_out = False
            if self._stream_fresh():
                self._apply_setpoint()
        if behaviour is Behaviour.LAND:
            self.landed_state = LandedState.LANDING
        return ACCEPTED

    def _cmd_set_mode(self, base_mode: float, p2: float, p3: float) -> int:
        if not _finite(base_mode) or not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        mode = self.profile.decode_set_mode(p2, p3)
        return DENIED if mode is None else self._request_mode(mode)

    def _on_set_mode_msg(self, msg: Any) -> None:
        # SET_MODE has no ack message of its own; the heartbeat shows the outcome.
        if msg.target_system != self.system_id:
            return
        if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._request_mode(int(msg.custom_mode))

    def _cmd_message_interval(self, msgid: float, interval_us: float) -> int:
        if not _finite(msgid, interval_us):
            return DENIED
        k = STREAM_INDEX.get(int(msgid))
        if k is None or (STREAMS[k] in _PX4_ONLY_STREAMS and self.profile.name != "px4"):
            return UNSUPPORTED
        if interval_us == -1:
            self.rates_hz[k] = 0.0
        elif interval_us == 0:
            self.rates_hz[k] = default_rates_hz(self.config)[k]
        elif interval_us > 0:
            # Faster than the sim step is pointless; cap there.
            self.rates_hz[k] = min(1e6 / interval_us, self.config.sim_rate_hz)
        else:
            return DENIED
        self.next_due_s[k] = self.now_s
        return ACCEPTED

    def _on_request_data_stream(self, msg: Any) -> None:
        """The legacy stream-group request ArduPilot ground stations still send (no ack)."""
        if not self._addressed(msg.target_system, msg.target_component):
            return
        names = DATA_STREAM_GROUPS.get(msg.req_stream_id)
        if names is None:
            return
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        for name in names:
            k = STREAMS.index(name)
            self.rates_hz[k] = min(hz, self.config.sim_rate_hz)
            self.next_due_s[k] = self.now_s

    def _cmd_request_message(self, msgid: float) -> int:
        if not _finite(msgid) or int(msgid) not in NAMES_BY_ID:
            return UNSUPPORTED
        self.requested_once.append(int(msgid))
        return ACCEPTED

    def _cmd_condition_yaw(self, p: list[float]) -> int:
        """ArduPilot CONDITION_YAW (GCS_MAVLINK_Copter, auto_yaw.set_fixed_yaw): heading param1 deg
        (0-360), at param2 deg/s (0: the default), param3 -1 counter-clockwise / 1 clockwise,
        param4 1 relative to the heading. (PX4 answers it UNSUPPORTED outside a mission.)"""
        angle, speed, direction, relative = p[0], p[1], p[2], p[3]
        if not (_finite(angle, speed, direction, relative) and 0.0 <= angle <= 360.0):
            return DENIED
        i = self.index
        f = self.fleet
        heading = float(f.yaw_rad[i])
        if relative:
            target = heading + math.radians(angle) * (-1.0 if direction < 0 else 1.0)
        else:
            target = math.radians(angle)
        f.yaw_target_rad[i] = (target + math.pi) % (2 * math.pi) - math.pi
        f.yaw_rate_rad_s[i] = np.nan
        limit = self.profile.yaw_rate_limit_deg_s
        f.yaw_rate_limit_rad_s[i] = math.radians(min(speed, limit) if speed > 0 else limit)
        return ACCEPTED

    def _on_ping(self, msg: Any) -> None:
        """PX4 MavlinkReceiver::handle_message_ping: a request (targets 0/0) goes back to the asker
        with its time and sequence. (ArduPilot: no PING handler found; it does not answer.)"""
        if self.profile.name == "px4" and msg.target_system == 0 and msg.target_component == 0:
            self.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()))  # fmt: skip

    def _cmd_get_message_interval(self, msgid: float, msg: Any) -> int:
        """MESSAGE_INTERVAL of one message: its interval in us, -1 when not streamed, 0 when this
        vehicle never sends it (ArduPilot GCS_MAVLINK::handle_command_get_message_interval; PX4
        MavlinkReceiver::get_message_interval answers the stream's interval likewise)."""
        if not _finite(msgid) or not 0 <= msgid < 1 << 24:
            return DENIED
        mid = int(msgid)
        k = STREAM_INDEX.get(mid)
        if k is not None:
            hz = float(self.rates_hz[k])
            interval = round(1e6 / hz) if hz > 0.0 else -1
        else:
            interval = -1 if mid in NAMES_BY_ID else 0
        self.send(mavlink.MAVLink_message_interval_message(mid, interval))
        return ACCEPTED

    def _cmd_set_home(self, p: list[float]) -> int:
        """DO_SET_HOME: param1 = 1 the current position, else latitude, longitude, altitude AMSL
        (params 5-7); PX4 Commander::handle_command, ArduPilot GCS_MAVLINK::handle_command_do_set_home."""
        if _finite(p[0]) and p[0] == 1.0:
            self.home_world = self.position.copy()
        else:
            lat, lon, alt = p[4], p[5], p[6]
            if not (_finite(lat, lon, alt) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return DENIED
            home = self.origins.world_from_geodetic(lat, lon, alt)
            if not np.all(np.isfinite(home)) or np.any(np.abs(home - self.position) > MAX_RANGE_M):
                return DENIED
            self.home_world = home
        self.requested_once.append(MSG_IDS["HOME_POSITION"])  # ground stations see the new home at once
        return ACCEPTED

    def _cmd_reposition(self, p: list[float], frame: int) -> int:
        """DO_REPOSITION (MAVSDK goto_location): fly to latitude, longitude, altitude (params 5-7,
        NaN = keep that coordinate), at ground speed param1 when > 0.

        PX4 (Commander::handle_command, then the navigator): only with the change-mode flag
        (param2 bit 0) and no other bit, else UNSUPPORTED; switches to AUTO.LOITER and goes
        there when armed. ArduPilot (GCS_MAVLINK_Copter::handle_command_int_do_reposition):
        DENIED outside GUIDED without the flag or for an invalid latitude/longitude; else
        GUIDED with that destination."""
        flags = int(p[1]) if _finite(p[1]) else 0
        px4 = self.profile.name == "px4"
        if px4 and (flags & 1 == 0 or flags & ~1):
            return UNSUPPORTED
        if not px4 and self.behaviour is not Behaviour.SETPOINT and not flags & 1:
            return DENIED
        lat, lon, alt = p[4], p[5], p[6]
        here_lat, here_lon, here_alt = (float(x) for x in self.origins.geodetic(self.position))
        if not _finite(lat, lon):
            if not px4:
                return DENIED
            lat, lon = here_lat, here_lon
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return DENIED
        if not _finite(alt):
            alt = here_alt
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt += self._home_alt_amsl_m()
        target = self.origins.world_from_geodetic(lat, lon, alt)
        if not np.all(np.isfinite(target)) or np.any(np.abs(target - self.position) > MAX_RANGE_M):
            return DENIED
        if px4:
            self._set_behaviour(Behaviour.HOLD)
        elif self.behaviour is not Behaviour.SETPOINT:
            self._set_behaviour(Behaviour.SETPOINT)
        if self.armed and not self._on_ground():
            self.fleet.set_position(self.index, target)
            self.setpoint_is_velocity = False
            if _finite(p[0]) and p[0] > 0.0:
                self.fleet.horizontal_limit_m_s[self.index] = min(float(p[0]), self.config.max_speed_m_s)
        return ACCEPTED

    def _cmd_change_speed(self, speed: float) -> int:
        if not _finite(speed) or not 0 < speed <= self.config.max_speed_m_s:
            return DENIED
        self.cruise_speed_m_s = float(speed)
        self.fleet.horizontal_limit_m_s[self.index] = self.cruise_speed_m_s
        return ACCEPTED

    # ------------------------------------------------------------------ missions
    def _on_mission(self, msg: Any) -> None:
        if self._addressed(msg.target_system, msg.target_component):
            self.missions.handle(msg, self.now_s)

    def _home_geodetic(self) -> tuple[float, float, float]:
        lat, lon, alt = self.origins.geodetic(self.home_world)
        return float(lat), float(lon), float(alt)

    def _mission_changed(self, mission_type: int) -> None:
        if mission_type == 0 and self.behaviour is Behaviour.MISSION:
            self._mission_begin()  # a new mission while flying one: start it from its first item

    def _mission_refusal(self) -> int | None:
        """Why AUTO.MISSION / AUTO cannot be entered now (a MAV_RESULT), or None."""
        items = self.missions.mission()
        if self.profile.name == "px4":
            if not items:  # Commander: mode requirement "mission" (auto_mission_available)
                self.statustext("Mode: no valid mission available", mavlink.MAV_SEVERITY_CRITICAL)
                return TEMPORARILY_REJECTED
            return None
        # ArduCopter ModeAuto::init: armed on the ground, the mission must start with a takeoff.
        seq = self.missions.current
        if self.armed and self._on_ground() and not (seq < len(items) and items[seq].command == 22):
            self.statustext("Auto: Missing Takeoff Cmd", mavlink.MAV_SEVERITY_CRITICAL)
            return FAILED
        return None

    def _cmd_mission_start(self, first: float) -> int:
        """MISSION_START. PX4 (Commander::handle_command): a valid mission and first item, then
        AUTO.MISSION and arming; ArduPilot: AUTO (set_mode), FAILED if that is refused."""
        items = self.missions.mission()
        if self.profile.name == "px4":
            if not items or not _finite(first) or not -1 <= first < len(items):
                self.statustext("Mission start denied", mavlink.MAV_SEVERITY_CRITICAL)
                return DENIED
            if first >= 0:
                self.missions.set_current(int(first))
            mode = self._request_mode(self.profile.mode_of(Behaviour.MISSION))
            if mode != ACCEPTED:
                return mode
            return self._cmd_arm([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        result = self._request_mode(self.profile.mode_of(Behaviour.MISSION))
        return ACCEPTED if result == ACCEPTED else FAILED

    def _mission_target(self, item: Any) -> FloatArray:
        """The world NED point an item flies to (its altitude relative to home in relative frames)."""
        if item.frame not in GLOBAL_FRAMES or (item.x == 0 and item.y == 0):
            lat, lon, _ = self.origins.geodetic(self.position)  # no position: where it is
            lat_deg, lon_deg = float(lat), float(lon)
        else:
            lat_deg, lon_deg = item.lat_deg, item.lon_deg
        alt = float(item.z) + (self._home_alt_amsl_m() if item.frame in RELATIVE_FRAMES else 0.0)
        if item.frame not in GLOBAL_FRAMES:
            alt = self._home_alt_amsl_m() - float(self.position[2])
        return self.origins.world_from_geodetic(lat_deg, lon_deg, alt)

    def _mission_begin(self) -> None:
        """Start flying the current item."""
        self.mission_arrived_s = None
        self.mission_landing = False
        items = self.missions.mission()
        seq = self.missions.current
        i = self.index
        while seq < len(items) and items[seq].command == DO_CHANGE_SPEED:
            self._cmd_change_speed(items[seq].params[1])  # param2: the speed, m/s (-1: no change)
            seq += 1
            self.missions.current = seq
        if seq >= len(items):
            self.fleet.hold_here(i)  # mission complete: hold where it is (both autopilots loiter)
            return
        item = items[seq]
        self.missions.send_current()
        if item.command == 20:  # NAV_RETURN_TO_LAUNCH
            self._set_behaviour(Behaviour.RTL)
            return
        target = self._mission_target(item)
        if item.command == 22:  # NAV_TAKEOFF: straight up to the item's altitude
            target[:2] = self.position[:2]
            self.takeoff_target_down = float(target[2])
        elif item.command == 21:  # NAV_LAND: to its position at the current altitude, then down
            target[2] = self.position[2]
        self.fleet.set_position(i, target)

    def _mission_step(self, on_ground: bool) -> bool:
        """Advance the mission; True when the tick is done (landed and disarmed)."""
        items = self.missions.mission()
        seq = self.missions.current
        if seq >= len(items):
            return False
        item = items[seq]
        i = self.index
        if self.mission_landing:
            if self._landing_step(on_ground):
                self._mission_reached(seq)
                return True
            return False
        target = self.fleet.target_ned_m[i]
        gap = self.position - target
        if item.command == 21:
            radius = 0.3  # over the landing point itself before it descends
        else:
            radius = item.params[1] if item.command == 16 and item.params[1] > 0.0 else MISSION_ACCEPTANCE_M
        if item.command == 22:
            arrived = abs(gap[2]) < 0.3
            if not arrived:
                self.landed_state = LandedState.TAKEOFF
        else:
            arrived = math.hypot(gap[0], gap[1]) < radius and abs(gap[2]) < 1.0
        if not arrived:
            return False
        if item.command == 22:
            self.landed_state = LandedState.IN_AIR
        if item.command == 21:  # over the landing point: descend
            self._start_land()
            self.mission_landing = True
            return False
        if self.mission_arrived_s is None:
            self.mission_arrived_s = self.now_s
        if item.command == 16 and self.now_s - self.mission_arrived_s < max(item.params[0], 0.0):
            return False  # NAV_WAYPOINT param1: hold time
        self._mission_reached(seq)
        self.missions.current = seq + 1
        self._mission_begin()
        return False

    def _landing_step(self, on_ground: bool) -> bool:
        """Touchdown, the land detector, then the auto-disarm; True once disarmed.

        Landed (EXTENDED_SYS_STATE ON_GROUND) after ``land_detect_s`` on the ground; PX4 then
        disarms after COM_DISARM_LAND more, ArduPilot's LAND at once. Both stay in the mode
        they landed in (PX4 Commander::handleAutoDisarm changes no mode; ArduCopter's LAND
        stays LAND)."""
        if not on_ground:
            self.touchdown_s = None
            self.landed_state = LandedState.LANDING
            return False
        if self.touchdown_s is None:
            self.touchdown_s = self.now_s
        on_ground_s = self.now_s - self.touchdown_s
        if on_ground_s < self.fs.land_detect_s:
            self.landed_state = LandedState.LANDING
            return False
        if self.landed_state != LandedState.ON_GROUND:
            self.landed_state = LandedState.ON_GROUND
            self.statustext("Landing complete")
        wait = self.fs.px4_disarm_land_s if self.profile.name == "px4" else 0.0
        if on_ground_s < self.fs.land_detect_s + wait:
            return False
        self.disarm("Disarmed after landing", keep_mode=True)
        return True

    def _mission_reached(self, seq: int) -> None:
        self.send(mavlink.MAVLink_mission_item_reached_message(seq))

    # ------------------------------------------------------------------ parameters
    def _param_value(self, index: int, reported_index: int | None = None) -> None:
        name, value, kind = self.params.wire(index)
        at = index if reported_index is None else reported_index
        self.send(mavlink.MAVLink_param_value_message(name.encode(), value, kind, len(self.params), at))

    def _param_error(self, msg: Any, name: str, index: int) -> None:
        """PX4's answer to a name or index it does not have (MavlinkParametersManager::send_error,
        addressed to the asker); ArduPilot does not answer."""
        if self.params.px4:
            error = mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
            self.send(mavlink.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                          name.encode()[:16], index, error))  # fmt: skip

    def _on_param_list(self, msg: Any) -> None:
        if self._addressed(msg.target_system, msg.target_component):
            for k in range(len(self.params)):
                self._param_value(k)

    def _on_param_read(self, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:  # by index (PX4 and ArduPilot both look the index up first)
            if msg.param_index < len(self.params):
                self._param_value(msg.param_index)
            else:
                self._param_error(msg, "", msg.param_index)
            return
        name = parse_param_id(msg.param_id)
        k = self.params.find(name)
        if k is None:
            self._param_error(msg, name, -1)
        else:
            self._param_value(k)

    def _on_param_set(self, msg: Any) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            return
        name = parse_param_id(msg.param_id)
        result = self.params.set(name, float(msg.param_value), int(msg.param_type))
        if result.index is None:
            if self.params.find(name) is None:
                self._param_error(msg, name, -1)
            return
        self._apply_params()
        # PX4 answers at the parameter's index; ArduPilot broadcasts it with index -1 (the
        # uint16 field carries it as 65535).
        self._param_value(result.index, None if self.params.px4 else 0xFFFF)
        if result.warning:
            self.statustext(result.warning, mavlink.MAV_SEVERITY_WARNING)

    def _apply_params(self) -> None:
        """The behaviour follows the parameters from now on (limits of the flight in progress too)."""
        cruise_changed = self.params.failsafe.cruise_speed_m_s != self.fs.cruise_speed_m_s
        self.fs = self.params.failsafe
        self.profile = make_profile(self.flavour, self.fs)
        self.battery.capacity_mah = self.fs.ardupilot_batt_capacity_mah
        if cruise_changed:
            self.cruise_speed_m_s = self.fs.cruise_speed_m_s
        i = self.index
        self.fleet.horizontal_limit_m_s[i] = self.cruise_speed_m_s
        self.fleet.vertical_limit_m_s[i] = self.fs.climb_speed_m_s
        if self.behaviour is Behaviour.LAND or (self.behaviour is Behaviour.RTL and self.rtl_phase == 2):
            self.fleet.velocity_ff_ned_m_s[i] = (0.0, 0.0, self.fs.land_speed_m_s)

    def _on_ftp(self, msg: Any) -> None:
        """No MAVLink FTP here: every request is refused at once (NAK), so a ground station
        falls back to the parameter protocol instead of waiting for its FTP timeout."""
        if msg.target_system not in (0, self.system_id) or msg.target_component not in (0, 1):
            return
        p = bytes(msg.payload)
        opcode = p[3]
        if opcode in (_FTP_ACK, _FTP_NAK, 0):
            return  # a reply, or nothing asked
        seq = (p[0] | p[1] << 8) + 1
        if opcode in (_FTP_TERMINATE_SESSION, _FTP_RESET_SESSIONS):
            reply_op, size, error = _FTP_ACK, 0, 0  # no session is open: nothing to end
        else:
            reply_op, size = _FTP_NAK, 1
            error = _FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_PATH_OPCODES else _FTP_ERR_INVALID_SESSION
        payload = [seq & 0xFF, seq >> 8 & 0xFF, p[2], reply_op, size, opcode, 0, 0, 0, 0, 0, 0, error]
        payload += [0] * (251 - len(payload))
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        self.send(mavlink.MAVLink_file_transfer_protocol_message(0, *to, payload))

    # ------------------------------------------------------------------ setpoints
    def _on_setpoint_local(self, msg: Any) -> None:
        if not self._setpoint_for_me(msg):
            return
        i, o = self.index, self.origins
        self._take_setpoint(decode_local(
            self.params.px4, msg, self.position, float(self.fleet.yaw_rad[i]),
            lambda p: o.world_from_local(i, p), lambda v: o.world_velocity_from_local(i, v),
        ))  # fmt: skip

    def _on_setpoint_global(self, msg: Any) -> None:
        if not self._setpoint_for_me(msg):
            return
        self._take_setpoint(decode_global(
            self.params.px4, msg, self.position, float(self.fleet.yaw_rad[self.index]),
            self.origins.world_from_geodetic, self._home_alt_amsl_m(),
        ))  # fmt: skip

    def _setpoint_for_me(self, msg: Any) -> bool:
        """Addressed here or broadcast (both autopilots); ArduPilot ignores setpoints outside GUIDED."""
        if not self._addressed(msg.target_system, msg.target_component):
            return False
        return self.params.px4 or self.behaviour is Behaviour.SETPOINT

    def _take_setpoint(self, decision: Decision) -> None:
        sp = decision.setpoint
        if sp is None:
            self.rejected_setpoints += 1
            if decision.stop and self.behaviour is Behaviour.SETPOINT:
                self._stand_still()  # ArduPilot: mode_guided.init(true)
            return
        if self.now_s - self.last_setpoint_s > self.profile.setpoint_timeout_s:
            self.stream_start_s = self.now_s
        self.last_setpoint_s = self.now_s
        self.setpoint = sp
        self.setpoint_is_velocity = bool(np.isfinite(sp.vel).any() or np.isfinite(sp.acc).any())
        if self.behaviour is Behaviour.SETPOINT:
            self.setpoint_timed_out = False
            self._apply_setpoint()

    def _stand_still(self) -> None:
        """Brake to a standstill (a zero-velocity target, altitude held), heading as it is."""
        i = self.index
        f = self.fleet
        f.hold_here(i)  # (also ends any acceleration, yaw target or yaw rate)
        f.target_mask[i, :2] = 0.0

    def _apply_setpoint(self) -> None:
        if not self.armed or self.setpoint is None:
            return
        if self.profile.setpoints_need_airborne and self.landed_state == LandedState.ON_GROUND:
            return
        i = self.index
        f = self.fleet
        sp = self.setpoint
        use_pos, use_vel, use_acc = np.isfinite(sp.pos), np.isfinite(sp.vel), np.isfinite(sp.acc)
        # Axes with no position, velocity or acceleration hold where they are; an acceleration
        # alone drives the velocity on from what it is now.
        neither = ~use_pos & ~use_vel & ~use_acc
        f.target_ned_m[i] = np.where(use_pos, sp.pos, self.position)
        f.target_mask[i] = (use_pos | neither).astype(np.float64)
        # An axis already driven by an acceleration goes on from its velocity target; one newly
        # driven starts from the velocity the vehicle has.
        accelerating = np.isfinite(f.acceleration_ned_m_s2[i])
        start = np.where(accelerating, f.velocity_ff_ned_m_s[i], f.velocity_ned_m_s[i])
        f.velocity_ff_ned_m_s[i] = np.where(use_vel, sp.vel, np.where(use_acc, start, 0.0))
        f.acceleration_ned_m_s2[i] = np.where(use_acc & ~use_vel, sp.acc, np.nan)
        # Setpoints may ask for more than the cruise speed, up to the airframe limit.
        f.horizontal_limit_m_s[i] = self.config.max_speed_m_s
        f.vertical_limit_m_s[i] = self.config.max_speed_m_s
        f.yaw_target_rad[i] = np.nan if sp.yaw is None else sp.yaw
        f.yaw_rate_rad_s[i] = np.nan if sp.yaw_rate is None else sp.yaw_rate
        f.yaw_rate_limit_rad_s[i] = math.radians(self.profile.yaw_rate_limit_deg_s)

    # ------------------------------------------------------------------ time
    def tick(self, now_s: float) -> None:
        """Timeouts and automatic transitions; called every sim step."""
        self.now_s = now_s
        i = self.index
        f = self.fleet
        if f.crashed[i]:
            if not self.crash_reported:
                self.crash_reported = True
                self.armed = False
                f.motors_on[i] = False
                self.landed_state = LandedState.ON_GROUND
                self.statustext("Crashed: vehicle down", mavlink.MAV_SEVERITY_EMERGENCY)
            return
        self._check_gcs_link()
        self._check_battery()
        self.missions.update(now_s)
        on_ground = self._on_ground()
        if not self.armed:
            self.landed_state = LandedState.ON_GROUND if on_ground else LandedState.IN_AIR
            return
        b = self.behaviour
        if b is Behaviour.TAKEOFF:
            if self.position[2] <= self.takeoff_target_down + 0.2:
                self.landed_state = LandedState.IN_AIR
                self.statustext("Takeoff complete")
                self._set_behaviour(self.profile.behaviour_after_takeoff)
                # Finish the climb in the hold rather than stopping 0.2 m short.
                self.fleet.target_ned_m[i, 2] = self.takeoff_target_down
            else:
                self.landed_state = LandedState.TAKEOFF
            return
        if b is Behaviour.MISSION and self._mission_step(on_ground):
            return
        if b is Behaviour.RTL and self.rtl_phase < 2:
            self._rtl_step()
        if b is Behaviour.LAND or (b is Behaviour.RTL and self.rtl_phase == 2):
            self._landing_step(on_ground)
            return
        if on_ground and f.velocity_ned_m_s[i, 2] >= -0.1:
            if self.landed_state != LandedState.ON_GROUND:
                self.ground_since_s = now_s
            self.landed_state = LandedState.ON_GROUND
            if now_s - self.ground_since_s >= self.fs.disarm_preflight_s:
                self.disarm("Disarmed: no takeoff")
                return
        else:
            self.landed_state = LandedState.IN_AIR
        if b is Behaviour.SETPOINT and not self._stream_fresh() and not self.setpoint_timed_out:
            self._setpoint_loss()
        self._check_fence()

    def _setpoint_loss(self) -> None:
        self.setpoint_timed_out = True
        if self.profile.setpoint_loss_leaves_mode:
            if self.last_setpoint_s == -math.inf and self.landed_state == LandedState.ON_GROUND:
                return
            self.statustext("Failsafe: offboard setpoints lost", mavlink.MAV_SEVERITY_WARNING)
            self._failsafe(self.profile.loss_action)
            self.after_setpoint_loss = True
        elif self.setpoint_is_velocity:
            # ArduPilot GUIDED: velocity commands expire, the vehicle stops and stays GUIDED.
            self.statustext("Guided velocity timeout: stopping", mavlink.MAV_SEVERITY_WARNING)
            self.fleet.hold_here(self.index)

    def _check_gcs_link(self) -> None:
        """Ground-station loss: PX4 NAV_DLL_ACT after COM_DL_LOSS_T, ArduPilot FS_GCS_ENABLE."""
        p = self.profile
        if self.gcs_heard_s is None or p.gcs_loss_action is None:
            return  # never heard a ground station (both autopilots wait for one), or disabled
        if not self.gcs_lost and self.now_s - self.gcs_heard_s > p.gcs_loss_s:
            self.gcs_lost = True
            self.statustext("Connection to ground station lost", mavlink.MAV_SEVERITY_WARNING)
            if not p.gcs_loss_level_triggered:
                self.gcs_loss_acted = True  # ArduPilot: one event per loss, armed or not
                self._gcs_loss_event()
                return
        if self.gcs_loss_due is not None and self.now_s >= self.gcs_loss_due[0]:
            action = self.gcs_loss_due[1]
            self.gcs_loss_due = None
            if not self.armed:
                return
            self.statustext(f"Failsafe: ground station lost, {action.value}", mavlink.MAV_SEVERITY_WARNING)
            self._failsafe(action)
            return
        if self.gcs_lost and p.gcs_loss_level_triggered and self.armed and not self.gcs_loss_acted:
            self._gcs_loss_event()

    def _gcs_loss_event(self) -> None:
        p = self.profile
        if not self.armed:
            return
        if p.gcs_loss_disarms_on_ground and self.landed_state == LandedState.ON_GROUND:
            self.disarm("GCS failsafe: disarming")  # Copter::should_disarm_on_failsafe
            return
        action = p.gcs_loss_response(self.behaviour, self.after_setpoint_loss)
        if action is None:
            return  # ignored in this mode: PX4 checks again if the mode changes
        self.gcs_loss_acted = True
        if p.gcs_loss_delay_s > 0 and action is not Behaviour.HOLD:
            # PX4 COM_FAIL_ACT_T: Hold first, then the action, unless the mode changes meanwhile.
            self.statustext(
                f"Failsafe: ground station lost, hold, {action.value} in {p.gcs_loss_delay_s:g} s",
                mavlink.MAV_SEVERITY_WARNING,
            )
            self._failsafe(Behaviour.HOLD)
            self.gcs_loss_due = (self.now_s + p.gcs_loss_delay_s, action)
            return
        self.statustext(f"Failsafe: ground station lost, {action.value}", mavlink.MAV_SEVERITY_WARNING)
        self._failsafe(action)

    def _failsafe(self, action: Behaviour) -> None:
        if action is Behaviour.LAND:
            self._set_behaviour(Behaviour.LAND)
            self.landed_state = LandedState.LANDING
        else:
            self._set_behaviour(action)

    def _check_battery(self) -> None:
        """The battery failsafe (sitl_sim/battery.py has the sources)."""
        fs, b = self.fs, self.battery
        if self.battery_due is not None and self.now_s >= self.battery_due[0]:
            action = self.battery_due[1]
            self.battery_due = None
            if self.armed and self.behaviour is Behaviour.HOLD:
                self._failsafe(action)
        if self.profile.name == "px4":
            event = b.px4_update(self.armed, fs.px4_bat_low_thr, fs.px4_bat_crit_thr, fs.px4_bat_emergen_thr,
                                 fs.px4_low_bat_act)  # fmt: skip
        else:
            event = b.ardupilot_update(
                self.now_s, self.armed, fs.ardupilot_batt_low_volt, fs.ardupilot_batt_crt_volt,
                fs.ardupilot_batt_low_mah, fs.ardupilot_batt_crt_mah, fs.ardupilot_batt_low_timer_s,
                fs.ardupilot_batt_fs_low_act, fs.ardupilot_batt_fs_crt_act,
            )  # fmt: skip
        if event is None:
            return
        severity = mavlink.MAV_SEVERITY_CRITICAL if event.level >= 2 else mavlink.MAV_SEVERITY_WARNING
        if event.action is None:
            self.statustext(event.text, severity)
            return
        action = Behaviour.LAND if event.action == "land" else Behaviour.RTL
        if self.profile.name != "px4" and self._on_ground():
            self.statustext(f"{event.text}: disarming", severity)  # Copter::should_disarm_on_failsafe
            self.disarm("Battery failsafe: disarmed")
            return
        if self.behaviour is action or (action is Behaviour.RTL and self.behaviour is Behaviour.LAND):
            self.statustext(event.text, severity)
            return
        delay = self.fs.px4_fail_act_s if self.profile.name == "px4" and self.fs.px4_fail_act_s > 0.1 else 0.0
        if delay:
            self.statustext(f"{event.text}: hold, {action.value} in {delay:g} s", severity)
            self._failsafe(Behaviour.HOLD)
            self.battery_due = (self.now_s + delay, action)
            return
        self.statustext(f"{event.text}: {action.value}", severity)
        self._failsafe(action)

    def _check_fence(self) -> None:
        radius = self.fs.geofence_radius_m
        max_alt = self.fs.geofence_max_alt_m
        if radius is None and max_alt is None:
            return
        d = self.position - self.home_world
        outside = (radius is not None and math.hypot(d[0], d[1]) > radius) or (
            max_alt is not None and -d[2] > max_alt
        )
        if outside and not self.fence_breached:
            self.fence_breached = True
            self.statustext("Geofence breached", mavlink.MAV_SEVERITY_CRITICAL)
            action = {"hold": Behaviour.HOLD, "land": Behaviour.LAND, "rtl": Behaviour.RTL}[
                self.fs.geofence_action
            ]
            self._failsafe(action)
        elif not outside:
            self.fence_breached = False

    # ------------------------------------------------------------------ faults
    @property
    def gps_fixed(self) -> bool:
        """A 3-D GNSS fix: after ``gps_lock_s`` from boot, while the receiver works."""
        return "gps" not in self.failed_sensors and self.now_s >= self.config.gps_lock_s

    def fail_sensor(self, sensor: str) -> None:
        """A sensor fails for good: SYS_STATUS shows it, arming is denied; losing the GNSS in the
        air lands (PX4's position-loss failsafe, ArduPilot's EKF failsafe, FS_EKF_ACTION land)."""
        self.failed_sensors.add(sensor)
        self.statustext(f"Sensor failure: {sensor}", mavlink.MAV_SEVERITY_CRITICAL)
        if sensor == "gps" and self.armed and not self._on_ground():
            self.statustext("Failsafe: position lost, landing", mavlink.MAV_SEVERITY_CRITICAL)
            self._failsafe(Behaviour.LAND)

    def fail_motors(self) -> None:
        self.motor_failed = True
        self.fleet.motors_on[self.index] = False
        self.statustext("Motor failure", mavlink.MAV_SEVERITY_EMERGENCY)
