"""Autopilot profiles: everything that differs between PX4 and ArduPilot, one class each.

The flight phases speak in generic modes (``flock``, ``hold``, ``land``,
``return``, ``takeoff``); a profile turns them into custom_mode numbers and
DO_SET_MODE parameters, reads a heartbeat back into a mode name, and states the
ordering rules (PX4 wants setpoints streaming before OFFBOARD; ArduPilot wants
GUIDED before arming and takeoff) and takeoff altitude semantics.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Literal

from swarmctl.link.codec import mavlink

__all__ = ["PROFILES", "ArduPilotProfile", "AutopilotProfile", "GenericMode", "Px4Profile", "profile_for"]

GenericMode = Literal["flock", "hold", "land", "return", "takeoff"]

_CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # 128


class AutopilotProfile(ABC):
    """What the controller must know about one autopilot family."""

    name: ClassVar[str]
    mav_autopilot: ClassVar[int]
    # Seconds of setpoint stream the autopilot wants before it accepts the flock mode.
    prestream_s: ClassVar[float]
    # The flock mode must be active before arming and takeoff (ArduPilot GUIDED takeoff).
    flock_mode_before_arm: ClassVar[bool]
    # The autopilot gives up on setpoints after this long (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT).
    setpoint_timeout_s: ClassVar[float]

    @abstractmethod
    def custom_mode(self, mode: GenericMode) -> int:
        """HEARTBEAT.custom_mode value of a generic mode."""

    @abstractmethod
    def mode_name(self, custom_mode: int) -> str:
        """The autopilot's own name for a heartbeat's custom_mode."""

    @abstractmethod
    def set_mode_params(self, mode: GenericMode, armed: bool) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``mode``."""

    @abstractmethod
    def takeoff_param7(self, altitude_rel_m: float, home_amsl_m: float) -> float:
        """NAV_TAKEOFF param7 for a takeoff to ``altitude_rel_m`` above home."""

    def is_mode(self, custom_mode: int, mode: GenericMode) -> bool:
        return custom_mode == self.custom_mode(mode)

    def flock_mode_name(self) -> str:
        return self.mode_name(self.custom_mode("flock"))


class Px4Profile(AutopilotProfile):
    """PX4: custom_mode main mode in bits 16-23, sub mode in bits 24-31."""

    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    prestream_s = 1.0
    flock_mode_before_arm = False
    setpoint_timeout_s = 1.0

    MAIN: ClassVar[dict[int, str]] = {
        1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
        7: "STABILIZED", 8: "RATTITUDE",
    }  # fmt: skip
    AUTO_SUB: ClassVar[dict[int, str]] = {
        1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
    }  # fmt: skip
    _MODES: ClassVar[dict[str, tuple[int, int]]] = {
        "flock": (6, 0),
        "hold": (4, 3),
        "land": (4, 6),
        "return": (4, 5),
        "takeoff": (4, 2),
    }

    def custom_mode(self, mode: GenericMode) -> int:
        main, sub = self._MODES[mode]
        return (main << 16) | (sub << 24)

    def mode_name(self, custom_mode: int) -> str:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = self.MAIN.get(main, f"MAIN{main}")
        if main == 4:
            return f"AUTO.{self.AUTO_SUB.get(sub, str(sub))}"
        return name

    def is_mode(self, custom_mode: int, mode: GenericMode) -> bool:
        main, sub = self._MODES[mode]
        got_main = (custom_mode >> 16) & 0xFF
        got_sub = (custom_mode >> 24) & 0xFF
        # OFFBOARD has no sub mode; PX4 may leave stale bits there.
        return got_main == main and (main != 4 or got_sub == sub)

    def set_mode_params(self, mode: GenericMode, armed: bool) -> tuple[float, float, float]:
        main, sub = self._MODES[mode]
        base = _CUSTOM_MODE_ENABLED | (_SAFETY_ARMED if armed else 0)
        return float(base), float(main), float(sub)

    def takeoff_param7(self, altitude_rel_m: float, home_amsl_m: float) -> float:
        return home_amsl_m + altitude_rel_m  # PX4 reads param7 as AMSL


class ArduPilotProfile(AutopilotProfile):
    """ArduPilot Copter: custom_mode is the flight mode number."""

    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    prestream_s = 0.0
    flock_mode_before_arm = True
    setpoint_timeout_s = 3.0

    NAMES: ClassVar[dict[int, str]] = {
        0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
        9: "LAND", 16: "POSHOLD", 17: "BRAKE",
    }  # fmt: skip
    _MODES: ClassVar[dict[str, int]] = {
        "flock": 4,
        "hold": 17,
        "land": 9,
        "return": 6,
        "takeoff": 4,  # ArduPilot takes off in GUIDED
    }

    def custom_mode(self, mode: GenericMode) -> int:
        return self._MODES[mode]

    def mode_name(self, custom_mode: int) -> str:
        return self.NAMES.get(custom_mode, f"MODE{custom_mode}")

    def set_mode_params(self, mode: GenericMode, armed: bool) -> tuple[float, float, float]:
        base = _CUSTOM_MODE_ENABLED | (_SAFETY_ARMED if armed else 0)
        return float(base), float(self._MODES[mode]), 0.0

    def takeoff_param7(self, altitude_rel_m: float, home_amsl_m: float) -> float:
        return altitude_rel_m  # ArduPilot reads param7 relative to home


PROFILES: dict[str, AutopilotProfile] = {"px4": Px4Profile(), "ardupilot": ArduPilotProfile()}


def profile_for(name: str) -> AutopilotProfile:
    """The profile of an autopilot named in a mission (``px4`` or ``ardupilot``)."""
    try:
        return PROFILES[name.lower()]
    except KeyError:
        raise ValueError(f"unknown autopilot {name!r}; expected one of {sorted(PROFILES)}") from None
