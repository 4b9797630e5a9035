"""Autopilot flavours: what differs between PX4 and ArduPilot Copter, in one profile each.

Owns mode numbers (custom_mode encoding), the mode a vehicle boots in, which mode
follows external setpoints (PX4 OFFBOARD, ArduPilot GUIDED), setpoint timeouts,
the ground-station-loss failsafe (PX4 data link loss, ArduPilot GCS failsafe) and
NAV_TAKEOFF altitude semantics, and how TIMESYNC is answered. The state machine in ``autopilot.py`` asks the
profile and never tests the flavour name itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from sitl_sim.config import FailsafeConfig

__all__ = ["ArduPilotProfile", "Behaviour", "Profile", "Px4Profile", "make_profile"]


class Behaviour(Enum):
    """What the simulated flight controller does, whatever the flavour calls the mode."""

    IDLE = "idle"  # manual-like modes: hold position in the air, nothing on the ground
    HOLD = "hold"
    TAKEOFF = "takeoff"
    SETPOINT = "setpoint"  # PX4 OFFBOARD / ArduPilot GUIDED
    LAND = "land"
    RTL = "rtl"
    MISSION = "mission"  # PX4 AUTO.MISSION / ArduPilot AUTO: flies the uploaded mission


def _px4_mode(main: int, sub: int = 0) -> int:
    # PX4 packs main mode in bits 16-23 and sub mode in bits 24-31 of custom_mode.
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Profile:
    """Common interface; subclasses hold the numbers."""

    name: str
    autopilot: int  # MAV_AUTOPILOT
    modes: dict[int, Behaviour]  # custom_mode -> behaviour (accepted modes)
    mode_names: dict[int, str]
    behaviour_mode: dict[Behaviour, int]  # behaviour -> custom_mode the vehicle reports
    boot_mode: int
    setpoint_timeout_s: float
    # GUIDED on ArduPilot holds still after the timeout; PX4 leaves OFFBOARD.
    setpoint_loss_leaves_mode: bool
    loss_action: Behaviour
    offboard_stream_s: float
    takeoff_requires_setpoint_mode: bool
    behaviour_after_takeoff: Behaviour
    # PX4 streams setpoints before OFFBOARD (and before arming in it); ArduPilot does not care.
    setpoint_stream_required: bool
    # ArduPilot GUIDED ignores setpoints until it has taken off.
    setpoints_need_airborne: bool
    behaviour_after_disarm: Behaviour
    takeoff_disarmed_result: int  # MAV_RESULT for NAV_TAKEOFF while disarmed
    takeoff_in_air_result: int  # ... and while already flying
    flight_sw_version: int  # AUTOPILOT_VERSION.flight_sw_version (major.minor.patch.type)
    param_bytewise: bool  # integer parameters as raw bits (PX4) or cast to float (ArduPilot)
    # The fastest yaw a setpoint gets: PX4 MC_YAWRATE_MAX (200 deg/s, AttitudeControl::update;
    # MPC_YAWRAUTO_MAX is for auto tasks, not offboard); ArduPilot ATC_SLEW_YAW (6000 cdeg/s,
    # AC_AttitudeControl::input_thrust_vector_rate_heading).
    yaw_rate_limit_deg_s: float
    # Ground-station loss (PX4 data link loss, ArduPilot GCS failsafe). Which heartbeats
    # count: None = any MAV_TYPE_GCS heartbeat (PX4), else only this system id's (ArduPilot
    # SYSID_MYGCS). Lost after gcs_loss_s without one, if one was ever heard.
    gcs_system_id: int | None
    gcs_loss_s: float
    gcs_loss_action: Behaviour | None  # None: the failsafe is disabled
    gcs_loss_delay_s: float  # PX4 COM_FAIL_ACT_T: Hold this long before a Return or Land
    # PX4 re-checks the failsafe every cycle while the link is lost; ArduPilot acts once.
    gcs_loss_level_triggered: bool
    gcs_loss_disarms_on_ground: bool  # ArduPilot: armed and landed -> disarm
    # TIMESYNC answers: PX4 addresses them to the requester (protocol v2, mavlink_timesync.cpp);
    # ArduPilot broadcasts them (v1, GCS_Common.cpp handle_timesync sends tc1 and ts1 only).
    timesync_answer_addressed: bool

    def mode_of(self, behaviour: Behaviour) -> int:
        return self.behaviour_mode[behaviour]

    def gcs_loss_response(self, behaviour: Behaviour, after_setpoint_loss: bool) -> Behaviour | None:
        """What the ground-station-loss failsafe switches to now, or None to carry on.

        ``after_setpoint_loss``: the vehicle is in ``behaviour`` because the setpoint-loss
        failsafe took it out of OFFBOARD (PX4 still counts OFFBOARD as the mode the user meant).
        """
        raise NotImplementedError

    def mode_name(self, custom_mode: int) -> str:
        return self.mode_names.get(custom_mode, f"0x{custom_mode:08x}")

    def decode_set_mode(self, param2: float, param3: float) -> int | None:
        """custom_mode requested by DO_SET_MODE's params 2/3, or None if not a valid number."""
        raise NotImplementedError

    def takeoff_alt_above_home_m(self, param7: float, home_alt_amsl_m: float, default_m: float) -> float:
        """Target altitude above home from NAV_TAKEOFF param7 (flavour semantics)."""
        raise NotImplementedError


# FailsafeBase::Action order (PX4 framework.h): the most severe active action wins.
_PX4_SEVERITY = {Behaviour.HOLD: 1, Behaviour.RTL: 2, Behaviour.LAND: 3}
# COM_DLL_EXCEPT bits (Failsafe::isFailsafeIgnored): 2 = auto modes, 4 = offboard.
_PX4_DLL_EXCEPT_BIT = {Behaviour.MISSION: 1, Behaviour.HOLD: 2, Behaviour.TAKEOFF: 2, Behaviour.RTL: 2,
                       Behaviour.SETPOINT: 4}  # fmt: skip


@dataclass(frozen=True)
class Px4Profile(Profile):
    gcs_loss_except: int = 0  # COM_DLL_EXCEPT

    def gcs_loss_response(self, behaviour: Behaviour, after_setpoint_loss: bool) -> Behaviour | None:
        # Failsafe::checkStateAndMode (src/modules/commander/failsafe/failsafe.cpp): the data
        # link loss is ignored when the intended mode is AUTO.LAND or excepted by COM_DLL_EXCEPT;
        # the offboard-loss fallback keeps OFFBOARD as the intended mode.
        action = self.gcs_loss_action
        intended = Behaviour.SETPOINT if after_setpoint_loss else behaviour
        if action is None or intended is Behaviour.LAND:
            return None
        if self.gcs_loss_except & _PX4_DLL_EXCEPT_BIT.get(intended, 0):
            return None
        if after_setpoint_loss and _PX4_SEVERITY[action] <= _PX4_SEVERITY.get(behaviour, 0):
            return None  # the offboard-loss action is at least as severe and stays
        return None if action is behaviour else action

    def decode_set_mode(self, param2: float, param3: float) -> int | None:
        if not (math.isfinite(param2) and math.isfinite(param3)):
            return None
        main, sub = int(param2), int(param3)
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return None
        # PX4 treats AUTO without a sub mode as its current/default AUTO sub mode; we use LOITER.
        if main == 4 and sub == 0:
            sub = 3
        return _px4_mode(main, sub)

    def takeoff_alt_above_home_m(self, param7: float, home_alt_amsl_m: float, default_m: float) -> float:
        # PX4 reads param7 as AMSL; NaN means MIS_TAKEOFF_ALT above home.
        if not math.isfinite(param7):
            return default_m
        return param7 - home_alt_amsl_m


# Modes whose Mode::is_autopilot() is true (ArduCopter/mode.h): GUIDED (and its takeoff),
# RTL, LAND. In the others (STABILIZE, ALT_HOLD, LOITER, POSHOLD, BRAKE) the GCS failsafe
# carries on: FS_OPTIONS' default bit 4, "continue if in pilot controlled modes".
_ARDUPILOT_AUTOPILOT_MODES = (Behaviour.SETPOINT, Behaviour.TAKEOFF, Behaviour.RTL, Behaviour.LAND,
                              Behaviour.MISSION)  # fmt: skip


@dataclass(frozen=True)
class ArduPilotProfile(Profile):
    def gcs_loss_response(self, behaviour: Behaviour, after_setpoint_loss: bool) -> Behaviour | None:
        # Copter::failsafe_gcs_on_event (ArduCopter/events.cpp): FS_GCS_ENABLE's action,
        # unless a pilot flies the mode; an unknown value falls back to RTL there.
        action = self.gcs_loss_action
        if action is None or behaviour not in _ARDUPILOT_AUTOPILOT_MODES:
            return None
        return None if action is behaviour else action

    def decode_set_mode(self, param2: float, param3: float) -> int | None:
        if not math.isfinite(param2) or not 0 <= param2 <= 255:
            return None
        return int(param2)

    def takeoff_alt_above_home_m(self, param7: float, home_alt_amsl_m: float, default_m: float) -> float:
        # ArduPilot Copter reads param7 as metres above home.
        if not math.isfinite(param7):
            return default_m
        return param7


PX4_MODE_NAMES = {
    _px4_mode(1): "MANUAL",
    _px4_mode(2): "ALTCTL",
    _px4_mode(3): "POSCTL",
    _px4_mode(4, 1): "AUTO.READY",
    _px4_mode(4, 2): "AUTO.TAKEOFF",
    _px4_mode(4, 3): "AUTO.LOITER",
    _px4_mode(4, 4): "AUTO.MISSION",
    _px4_mode(4, 5): "AUTO.RTL",
    _px4_mode(4, 6): "AUTO.LAND",
    _px4_mode(5): "ACRO",
    _px4_mode(6): "OFFBOARD",
    _px4_mode(7): "STABILIZED",
}
PX4_MODES = {
    _px4_mode(1): Behaviour.IDLE,
    _px4_mode(2): Behaviour.IDLE,
    _px4_mode(3): Behaviour.IDLE,
    _px4_mode(4, 2): Behaviour.TAKEOFF,
    _px4_mode(4, 3): Behaviour.HOLD,
    _px4_mode(4, 4): Behaviour.MISSION,
    _px4_mode(4, 5): Behaviour.RTL,
    _px4_mode(4, 6): Behaviour.LAND,
    _px4_mode(6): Behaviour.SETPOINT,
    _px4_mode(7): Behaviour.IDLE,
}
PX4_BEHAVIOUR_MODE = {
    Behaviour.IDLE: _px4_mode(3),
    Behaviour.HOLD: _px4_mode(4, 3),
    Behaviour.TAKEOFF: _px4_mode(4, 2),
    Behaviour.SETPOINT: _px4_mode(6),
    Behaviour.LAND: _px4_mode(4, 6),
    Behaviour.RTL: _px4_mode(4, 5),
    Behaviour.MISSION: _px4_mode(4, 4),
}

ARDUPILOT_MODE_NAMES = {
    0: "STABILIZE",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
}
ARDUPILOT_MODES = {
    0: Behaviour.IDLE,
    2: Behaviour.IDLE,
    3: Behaviour.MISSION,
    4: Behaviour.SETPOINT,
    5: Behaviour.HOLD,
    6: Behaviour.RTL,
    9: Behaviour.LAND,
    16: Behaviour.HOLD,
    17: Behaviour.HOLD,
}
ARDUPILOT_BEHAVIOUR_MODE = {
    Behaviour.IDLE: 0,
    Behaviour.HOLD: 5,
    # ArduPilot's takeoff is a sub-state of GUIDED, not a mode of its own.
    Behaviour.TAKEOFF: 4,
    Behaviour.SETPOINT: 4,
    Behaviour.LAND: 9,
    Behaviour.RTL: 6,
    Behaviour.MISSION: 3,
}

_ACTIONS = {"hold": Behaviour.HOLD, "land": Behaviour.LAND, "rtl": Behaviour.RTL}
_GCS_LOSS_ACTIONS: dict[str, Behaviour | None] = {"disabled": None, **_ACTIONS}


def make_profile(flavour: str, failsafe: FailsafeConfig) -> Profile:
    if flavour == "px4":
        return Px4Profile(
            name="px4",
            autopilot=12,
            modes=PX4_MODES,
            mode_names=PX4_MODE_NAMES,
            behaviour_mode=PX4_BEHAVIOUR_MODE,
            boot_mode=_px4_mode(4, 3),
            setpoint_timeout_s=failsafe.px4_offboard_loss_s,
            setpoint_loss_leaves_mode=True,
            loss_action=_ACTIONS[failsafe.px4_offboard_loss_action],
            offboard_stream_s=failsafe.px4_offboard_stream_s,
            takeoff_requires_setpoint_mode=False,
            behaviour_after_takeoff=Behaviour.HOLD,
            setpoint_stream_required=True,
            setpoints_need_airborne=False,
            behaviour_after_disarm=Behaviour.HOLD,
            takeoff_disarmed_result=0,  # ACCEPTED: enters AUTO.TAKEOFF, climbs once armed
            takeoff_in_air_result=0,  # ACCEPTED
            flight_sw_version=(1 << 24) | (15 << 16) | 255,  # 1.15.0 release
            param_bytewise=True,
            yaw_rate_limit_deg_s=200.0,
            gcs_system_id=None,
            gcs_loss_s=float(failsafe.px4_dl_loss_s),
            gcs_loss_action=_GCS_LOSS_ACTIONS[failsafe.px4_dl_loss_action],
            # FailsafeBase::checkFailsafe: the delay applies when COM_FAIL_ACT_T > 0.1 s.
            gcs_loss_delay_s=failsafe.px4_fail_act_s if failsafe.px4_fail_act_s > 0.1 else 0.0,
            gcs_loss_level_triggered=True,
            gcs_loss_disarms_on_ground=False,
            timesync_answer_addressed=True,
            gcs_loss_except=failsafe.px4_dll_except,
        )
    if flavour == "ardupilot":
        return ArduPilotProfile(
            name="ardupilot",
            autopilot=3,
            modes=ARDUPILOT_MODES,
            mode_names=ARDUPILOT_MODE_NAMES,
            behaviour_mode=ARDUPILOT_BEHAVIOUR_MODE,
            boot_mode=0,
            setpoint_timeout_s=failsafe.ardupilot_guided_timeout_s,
            setpoint_loss_leaves_mode=False,
            loss_action=Behaviour.HOLD,
            offboard_stream_s=0.0,
            takeoff_requires_setpoint_mode=True,
            behaviour_after_takeoff=Behaviour.SETPOINT,
            setpoint_stream_required=False,
            setpoints_need_airborne=True,
            behaviour_after_disarm=Behaviour.IDLE,
            takeoff_disarmed_result=4,  # FAILED
            takeoff_in_air_result=2,  # DENIED
            flight_sw_version=(4 << 24) | (5 << 16) | 255,  # 4.5.0 release
            param_bytewise=False,
            yaw_rate_limit_deg_s=60.0,
            gcs_system_id=failsafe.ardupilot_gcs_system_id,
            gcs_loss_s=failsafe.ardupilot_gcs_timeout_s,
            gcs_loss_action=_GCS_LOSS_ACTIONS[failsafe.ardupilot_gcs_failsafe],
            gcs_loss_delay_s=0.0,
            gcs_loss_level_triggered=False,
            gcs_loss_disarms_on_ground=True,
            timesync_answer_addressed=False,
        )
    raise ValueError(f"unknown flavour {flavour!r}")
