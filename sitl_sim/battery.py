"""Each vehicle's battery: charge, voltage, and the battery failsafe as each autopilot runs it.

Owns the charge model (a 4S LiPo drained linearly over ``flight_time_s`` of armed time,
16.8 V full to 13.2 V empty, ``capacity_mah``) and the decision the autopilot state machine
acts on. Sources:

- PX4 ``src/lib/battery/battery.cpp`` ``Battery::determineWarning`` (remaining against
  BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05) and
  ``src/modules/commander/failsafe/failsafe.cpp`` ``Failsafe::fromBatteryWarningActParam``
  (COM_LOW_BAT_ACT 0 warning, 2 land, 3 return at critical / land at emergency; low only
  warns; nothing while disarmed; a level already reached when arming only warns until it
  gets worse); the action waits COM_FAIL_ACT_T in Hold (``FailsafeBase::checkFailsafe``);
  BATTERY_STATUS.charge_state OK / LOW / CRITICAL / EMERGENCY;
- ArduPilot ``libraries/AP_BattMonitor/AP_BattMonitor_Backend.cpp`` ``update_failsafes``
  (voltage below BATT_LOW_VOLT / BATT_CRT_VOLT for BATT_LOW_TIMER s, or remaining mAh
  below BATT_LOW_MAH / BATT_CRT_MAH; only while armed, escalating only) and
  ``ArduCopter/events.cpp`` ``Copter::handle_battery_failsafe`` (landed: disarm; else
  BATT_FS_LOW_ACT / BATT_FS_CRT_ACT); charge_state from the latched level, no EMERGENCY.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Battery", "BatteryEvent"]

FULL_MV = 16800  # 4S LiPo, full
EMPTY_MV = 13200
OK, LOW, CRITICAL, EMERGENCY = 0, 1, 2, 3  # levels (and MAV_BATTERY_CHARGE_STATE_OK + level)

# ArduPilot BATT_FS_*_ACT values and what the simulator flies for them.
ARDUPILOT_ACTIONS = {0: None, 1: "land", 2: "rtl", 3: "rtl", 4: "land", 6: "rtl", 7: "land"}  # 5 terminate


@dataclass(frozen=True)
class BatteryEvent:
    """A new failsafe level: what to say, and the action (None: warn only)."""

    level: int
    text: str
    action: str | None  # "land" | "rtl"


class Battery:
    def __init__(self, flight_time_s: float, capacity_mah: float = 3300.0) -> None:
        self.flight_time_s = flight_time_s
        self.capacity_mah = capacity_mah
        self.used_s = 0.0
        self.level = OK  # the failsafe level reached (latched)
        self.low_volt_since: float | None = None
        self.crit_volt_since: float | None = None

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.used_s / self.flight_time_s)

    @property
    def voltage_mv(self) -> int:
        return int(EMPTY_MV + (FULL_MV - EMPTY_MV) * self.remaining)

    @property
    def remaining_mah(self) -> float:
        return self.capacity_mah * self.remaining

    def px4_level(self, low: float, crit: float, emergency: float) -> int:
        r = self.remaining
        return EMERGENCY if r < emergency else CRITICAL if r < crit else LOW if r < low else OK

    def px4_update(
        self, armed: bool, low: float, crit: float, emergency: float, act: int
    ) -> BatteryEvent | None:
        level = self.px4_level(low, crit, emergency)
        if not armed or level <= self.level:
            return None
        self.level = level
        name = {LOW: "Low", CRITICAL: "Critical", EMERGENCY: "Emergency"}[level]
        action = None
        if level >= CRITICAL and act == 2:
            action = "land"
        elif level >= CRITICAL and act == 3:
            action = "rtl" if level == CRITICAL else "land"
        return BatteryEvent(level, f"{name} battery level", action)

    def armed_now(self, low: float, crit: float, emergency: float) -> None:
        """PX4: a level already reached when arming only warns until it gets worse."""
        self.level = self.px4_level(low, crit, emergency)

    def ardupilot_update(
        self, now_s: float, armed: bool, low_volt: float, crt_volt: float, low_mah: float, crt_mah: float,
        timer_s: float, low_act: int, crt_act: int,
    ) -> BatteryEvent | None:  # fmt: skip
        if not armed:
            self.low_volt_since = self.crit_volt_since = None
            return None
        volts = self.voltage_mv / 1000.0
        self.low_volt_since = _since(self.low_volt_since, now_s, low_volt > 0.0 and volts < low_volt)
        self.crit_volt_since = _since(self.crit_volt_since, now_s, crt_volt > 0.0 and volts < crt_volt)

        def held(since: float | None) -> bool:
            return timer_s > 0.0 and since is not None and now_s - since > timer_s

        critical = held(self.crit_volt_since) or (crt_mah > 0.0 and self.remaining_mah < crt_mah)
        low = held(self.low_volt_since) or (low_mah > 0.0 and self.remaining_mah < low_mah)
        level = CRITICAL if critical else LOW if low else OK
        if level <= self.level:
            return None
        self.level = level
        act = crt_act if level == CRITICAL else low_act
        name = "Critical" if level == CRITICAL else "Low"
        return BatteryEvent(level, f"Battery failsafe: {name.lower()}", ARDUPILOT_ACTIONS.get(act))


def _since(since: float | None, now_s: float, below: bool) -> float | None:
    if not below:
        return None
    return now_s if since is None else since
