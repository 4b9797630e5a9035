"""The bundled SITL's plain settings and their bounds, in one table for both sides.

``sitl_sim.config`` reads its world/config file's scalar settings (``speedup``,
``sim_rate_hz``, ..., the ``ports`` and ``failsafe`` sections) with these tables, and
``swarmctl check`` validates a mission's ``sitl.options`` with the same ones (swarmctl
never imports sitl_sim: ``fly --sitl`` writes the options into the SITL's config file),
so a value ``check`` accepts is one the SITL accepts, and the other way round.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from swarmctl.schema import (
    MAX_ACCEL_M_S2,
    MAX_DISTANCE_M,
    MAX_LATENCY_MS,
    MAX_RATE_HZ,
    MAX_SPEED_M_S,
    MAX_TIME_S,
    Section,
    describe,
)

__all__ = [
    "ARDUPILOT_GCS_LOSS_ACTIONS",
    "FAILSAFE_ACTIONS",
    "FAILSAFE_SETTINGS",
    "FAULT_SETTINGS",
    "OPTION_SETTINGS",
    "PORT_SETTINGS",
    "PX4_GCS_LOSS_ACTIONS",
    "WORLD_SETTINGS",
    "Setting",
    "check_options",
    "read_settings",
]

FAILSAFE_ACTIONS: tuple[str, ...] = ("hold", "land", "rtl")
# Ground-station loss actions: PX4 NAV_DLL_ACT (0 disabled, 1 hold, 2 rtl, 3 land) and
# ArduPilot FS_GCS_ENABLE (0 disabled, 1 rtl, 5 land).
PX4_GCS_LOSS_ACTIONS: tuple[str, ...] = ("disabled", "hold", "rtl", "land")
ARDUPILOT_GCS_LOSS_ACTIONS: tuple[str, ...] = ("disabled", "rtl", "land")

_PARAM_S = 3600.0   # an autopilot timer parameter: an hour is past any autopilot's range
_ALT_M = 10_000.0   # an altitude above home


@dataclass(frozen=True)
class Setting:
    """One setting: ``kind`` number | integer | optional_number | optional_integer | choice | host."""

    kind: str
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    choices: tuple[str, ...] = ()

    def read(self, sec: Section, key: str, default: Any) -> Any:
        if self.kind == "number":
            return sec.number(key, default, minimum=self.minimum, maximum=self.maximum,
                              exclusive_minimum=self.exclusive_minimum)
        if self.kind == "optional_number":
            return sec.optional_number(key, minimum=self.minimum, maximum=self.maximum,
                                       exclusive_minimum=self.exclusive_minimum)
        if self.kind == "integer":
            return sec.integer(key, default, minimum=_int(self.minimum), maximum=_int(self.maximum))
        if self.kind == "optional_integer":
            return sec.optional_integer(key, minimum=_int(self.minimum), maximum=_int(self.maximum))
        if self.kind == "choice":
            return sec.choice(key, self.choices, default)
        if self.kind == "host":
            # null, an empty string (or any other empty value) means the default
            host = sec.raw(key, None) or default
            if not isinstance(host, str):
                sec.fail(key, f"expected a host name or address, got {describe(host)}")
            return host
        raise AssertionError(self.kind)


def _int(x: float | None) -> int | None:
    return None if x is None else int(x)


def _num(lo: float, hi: float, *, above: bool = False) -> Setting:
    """A number in [lo, hi], or (lo, hi] with ``above``."""
    return Setting("number", lo, hi, exclusive_minimum=above)


# Top-level settings of a world/config file that a mission's sitl.options may also pass.
OPTION_SETTINGS: dict[str, Setting] = {
    "sim_rate_hz": _num(0.0, MAX_RATE_HZ, above=True),
    "position_rate_hz": _num(0.0, MAX_RATE_HZ, above=True),
    "collision_distance_m": _num(0.0, 1000.0, above=True),
    "range_sensor_max_m": _num(0.0, 1000.0, above=True),
    "range_sensor_rate_hz": _num(0.0, MAX_RATE_HZ),   # 0 = no range sensor
    "time_constant_s": _num(0.0, 60.0, above=True),
    "max_accel_m_s2": _num(0.0, MAX_ACCEL_M_S2, above=True),
    "max_speed_m_s": _num(0.0, MAX_SPEED_M_S, above=True),
    "wind_gust_std_m_s": _num(0.0, 50.0),
}

# The other scalar top-level settings of a world/config file (the mission sets these itself).
WORLD_SETTINGS: dict[str, Setting] = {
    "speedup": _num(0.0, 1000.0, above=True),
    "wind_rejection_s": _num(0.0, 60.0),
    "gps_lock_s": _num(0.0, 3600.0),
    "battery_flight_time_s": _num(1.0, MAX_TIME_S),
    "seed": Setting("integer", 0, 2**31 - 1),
    **OPTION_SETTINGS,
}

PORT_SETTINGS: dict[str, Setting] = {
    "base_port": Setting("integer", 0, 65535),
    "shared_port": Setting("optional_integer", 0, 65535),
    "gcs_port": Setting("optional_integer", 0, 65535),
    "target_host": Setting("host"),
    "bind_host": Setting("host"),
}

FAILSAFE_SETTINGS: dict[str, Setting] = {
    "px4_offboard_loss_s": _num(0.0, _PARAM_S),
    "px4_offboard_loss_action": Setting("choice", choices=FAILSAFE_ACTIONS),
    "px4_offboard_stream_s": _num(0.0, _PARAM_S),
    "px4_dl_loss_s": Setting("integer", 1, 3600),
    "px4_dl_loss_action": Setting("choice", choices=PX4_GCS_LOSS_ACTIONS),
    "px4_fail_act_s": _num(0.0, _PARAM_S),
    "px4_dll_except": Setting("integer", 0, 31),
    "ardupilot_guided_timeout_s": _num(0.0, _PARAM_S),
    "ardupilot_gcs_failsafe": Setting("choice", choices=ARDUPILOT_GCS_LOSS_ACTIONS),
    "ardupilot_gcs_timeout_s": _num(0.0, _PARAM_S, above=True),
    "ardupilot_gcs_system_id": Setting("integer", 1, 255),
    "disarm_preflight_s": _num(0.0, _PARAM_S),
    "land_detect_s": _num(0.0, 60.0),
    "px4_disarm_land_s": _num(0.0, 60.0),
    "takeoff_alt_m": _num(0.1, _ALT_M),
    "rtl_alt_m": _num(0.0, _ALT_M),
    "geofence_radius_m": Setting("optional_number", 0.0, MAX_DISTANCE_M),
    "geofence_max_alt_m": Setting("optional_number", 0.0, _ALT_M),
    "geofence_action": Setting("choice", choices=FAILSAFE_ACTIONS),
}

# The numeric settings of a fault (faults[i] of a config file, sitl.faults[i] of a mission).
FAULT_SETTINGS: dict[str, Setting] = {
    "at_s": _num(0.0, MAX_TIME_S),
    "loss_fraction": _num(0.0, 1.0),
    "latency_ms": _num(0.0, MAX_LATENCY_MS),
    "jitter_ms": _num(0.0, MAX_LATENCY_MS),
    "std_m": _num(0.0, 1000.0),
    "correlation_s": _num(0.0, MAX_TIME_S),
}


def read_settings(sec: Section, table: Mapping[str, Setting], defaults: Any) -> dict[str, Any]:
    """Every setting of ``table`` read from ``sec``, absent ones from ``defaults``' attributes
    (a dataclass instance). Does not call ``sec.finish()``."""
    return {key: s.read(sec, key, getattr(defaults, key, None)) for key, s in table.items()}


def check_options(sec: Section) -> None:
    """Validate a mission's ``sitl.options`` as the SITL will read them: only the keys of
    :data:`OPTION_SETTINGS`, ``ports`` and ``failsafe``, each within its bounds."""
    sec.only((*OPTION_SETTINGS, "ports", "failsafe"))
    for key, s in OPTION_SETTINGS.items():
        if sec.has(key):
            s.read(sec, key, None)
    for name, table in (("ports", PORT_SETTINGS), ("failsafe", FAILSAFE_SETTINGS)):
        sub = sec.section(name)
        if sub is None:
            continue
        sub.only(tuple(table))
        for key, s in table.items():
            if sub.has(key):
                s.read(sub, key, "127.0.0.1" if s.kind == "host" else None)
        sub.finish()
    sec.finish()
