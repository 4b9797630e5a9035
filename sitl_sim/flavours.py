"""Autopilot flavours: what differs between PX4 and ArduPilot Copter, in one profile each.

Owns mode numbers (custom_mode encoding), the mode a vehicle boots in, which mode
follows external setpoints (PX4 OFFBOARD, ArduPilot GUIDED), setpoint timeouts,
and NAV_TAKEOFF altitude semantics. The state machine in ``autopilot.py`` asks the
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

    def mode_of(self, behaviour: Behaviour) -> int:
        return self.behaviour_mode[behaviour]

    def mode_name(self, custom_mode: int) -> str:
        return self.mode_names.get(custom_mode, f"0x{custom_mode:08x}")

    def decode_set_mode(self, param2: float, param3: float) -> int | None:
        """custom_mode requested by DO_SET_MODE's params 2/3, or None if not a valid number."""
        raise NotImplementedError

    def takeoff_alt_above_home_m(self, param7: float, home_alt_amsl_m: float, default_m: float) -> float:
        """Target altitude above home from NAV_TAKEOFF param7 (flavour semantics)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Px4Profile(Profile):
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


@dataclass(frozen=True)
class ArduPilotProfile(Profile):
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
}

_ACTIONS = {"hold": Behaviour.HOLD, "land": Behaviour.LAND, "rtl": Behaviour.RTL}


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
        )
    raise ValueError(f"unknown flavour {flavour!r}")
