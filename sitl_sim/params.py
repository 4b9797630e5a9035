"""Each vehicle's parameter store, in its autopilot's names, types and encodings.

Owns the names and values a vehicle reports and accepts over the MAVLink parameter
protocol (PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE), and how
they map onto the simulator's :class:`~sitl_sim.config.FailsafeConfig` (failsafe
timeouts and actions, takeoff and RTL altitudes, fence, cruise and land speeds): a set
changes the vehicle's behaviour from then on (``autopilot.py`` reads the config the store
derives). The values start from the simulator's configuration and live for the run.

How a set is taken, per autopilot (the sources the behaviour follows):

- PX4, ``src/modules/mavlink/mavlink_parameters.cpp`` ``handle_message``: an unknown
  name is answered with PARAM_ERROR (MAV_PARAM_ERROR_DOES_NOT_EXIST), a set whose
  MAV_PARAM_TYPE differs from the parameter's (INT32 or REAL32) gets no answer, any
  other value is stored as given (integers travel bytewise in the float field) and
  answered with PARAM_VALUE at the parameter's index.
- ArduPilot, ``libraries/GCS_MAVLink/GCS_Param.cpp`` ``handle_param_set``: an unknown
  name gets no answer; ``AP_Param::set_float`` ignores NaN and infinities and casts to
  integer types after adding 0.01 away from zero, clamped to the type's range; the
  answer is PARAM_VALUE with index -1 (``GCS::send_parameter_value``).

A value the simulator cannot act out (an action it does not model, a speed of 0) is
stored and reported as the autopilot would, and the behaviour keeps its previous
setting; :meth:`ParamStore.set` says so, for a STATUSTEXT.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sitl_sim.config import FailsafeConfig
from swarmctl.errors import FileError, ParamsError
from swarmctl.files import PARAMS_LIMIT, read_text_bounded

__all__ = ["INT8", "INT16", "INT32", "REAL32", "ParamStore", "SetResult", "parse_param_id"]

REAL32 = 9  # MAV_PARAM_TYPE_REAL32
INT32 = 6  # MAV_PARAM_TYPE_INT32
INT16 = 4  # MAV_PARAM_TYPE_INT16 (ArduPilot AP_Int16)
INT8 = 2  # MAV_PARAM_TYPE_INT8 (ArduPilot AP_Int8)
_INT_RANGE = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-(2**31), 2**31 - 1)}

# Enum values from PX4-Autopilot src/modules/commander/commander_params.yaml (COM_OBL_RC_ACT,
# NAV_DLL_ACT), src/modules/navigator/geofence_params.c (GF_ACTION) and ArduPilot
# ArduCopter/Parameters.cpp (FS_GCS_ENABLE), libraries/AC_Fence/AC_Fence.cpp (FENCE_ACTION).
# Each maps the values the simulator acts out; a value missing from a map is stored only.
_PX4_OBL_ACTION = {"hold": 5, "land": 4, "rtl": 3}  # COM_OBL_RC_ACT (0-2 pilot modes, 6 terminate, 7 disarm)
_PX4_DLL_ACTION = {"disabled": 0, "hold": 1, "rtl": 2, "land": 3}  # NAV_DLL_ACT
_PX4_GF_ACTION = {"hold": 2, "rtl": 3, "land": 5}  # GF_ACTION (0 none, 1 warning, 4 terminate)
_ARDUPILOT_GCS_ACTION = {"disabled": 0, "rtl": 1, "land": 5}  # FS_GCS_ENABLE
_ARDUPILOT_BATT_ACTIONS = (0, 1, 2, 3, 4, 6, 7)  # BATT_FS_*_ACT values flown (sitl_sim/battery.py)
_ARDUPILOT_FENCE_ACTION = {"rtl": 1, "land": 2, "hold": 4}  # FENCE_ACTION (4 = brake)

Getter = Callable[[FailsafeConfig, int], float]
# (the config so far, the value set) -> the config with it applied, or None: not acted out
Setter = Callable[[FailsafeConfig, float], FailsafeConfig | None]


@dataclass(frozen=True)
class _Spec:
    name: str
    kind: int  # MAV_PARAM_TYPE
    get: Getter
    put: Setter | None = None  # None: stored and reported only (no behaviour follows it)


@dataclass(frozen=True)
class SetResult:
    """What a PARAM_SET did: the index answered (None: no answer), and any warning."""

    index: int | None
    warning: str | None = None


def _with(fs: FailsafeConfig, name: str, value: Any) -> FailsafeConfig:
    changes: dict[str, Any] = {name: value}
    return replace(fs, **changes)


def _field(name: str, scale: float = 1.0, positive: bool = False, whole: bool = False) -> Setter:
    """A setter of one FailsafeConfig field from the value / ``scale`` (e.g. cm -> m)."""

    def put(fs: FailsafeConfig, value: float) -> FailsafeConfig | None:
        v = value / scale
        if not math.isfinite(v) or v < 0.0 or (positive and v <= 0.0):
            return None
        return _with(fs, name, int(v) if whole else v)

    return put


def _enum(name: str, table: dict[str, int]) -> Setter:
    back = {v: k for k, v in table.items()}

    def put(fs: FailsafeConfig, value: float) -> FailsafeConfig | None:
        action = back.get(int(value)) if math.isfinite(value) else None
        return None if action is None else _with(fs, name, action)

    return put


def _choice(name: str, values: tuple[int, ...]) -> Setter:
    """An enum parameter kept as its number; values the simulator does not fly are refused."""

    def put(fs: FailsafeConfig, value: float) -> FailsafeConfig | None:
        return _with(fs, name, int(value)) if math.isfinite(value) and int(value) in values else None

    return put


def _fence_limit(name: str) -> Setter:
    """PX4 GF_MAX_HOR_DIST / GF_MAX_VER_DIST: 0 (or less) switches that limit off."""

    def put(fs: FailsafeConfig, value: float) -> FailsafeConfig | None:
        if not math.isfinite(value):
            return None
        return _with(fs, name, value if value > 0.0 else None)

    return put


def _opt(x: float | None) -> float:
    return 0.0 if x is None else float(x)


_PX4: tuple[_Spec, ...] = (
    _Spec("MAV_SYS_ID", INT32, lambda fs, sid: float(sid)),  # takes effect at reboot
    _Spec("COM_OF_LOSS_T", REAL32, lambda fs, _: fs.px4_offboard_loss_s, _field("px4_offboard_loss_s")),
    _Spec(
        "COM_OBL_RC_ACT",
        INT32,
        lambda fs, _: float(_PX4_OBL_ACTION[fs.px4_offboard_loss_action]),
        _enum("px4_offboard_loss_action", _PX4_OBL_ACTION),
    ),
    _Spec("COM_DL_LOSS_T", INT32, lambda fs, _: float(fs.px4_dl_loss_s), _field("px4_dl_loss_s", whole=True)),
    _Spec(
        "NAV_DLL_ACT",
        INT32,
        lambda fs, _: float(_PX4_DLL_ACTION[fs.px4_dl_loss_action]),
        _enum("px4_dl_loss_action", _PX4_DLL_ACTION),
    ),
    _Spec("COM_FAIL_ACT_T", REAL32, lambda fs, _: fs.px4_fail_act_s, _field("px4_fail_act_s")),
    _Spec(
        "COM_DLL_EXCEPT", INT32, lambda fs, _: float(fs.px4_dll_except), _field("px4_dll_except", whole=True)
    ),
    _Spec("COM_DISARM_PRFLT", REAL32, lambda fs, _: fs.disarm_preflight_s, _field("disarm_preflight_s")),
    _Spec("COM_DISARM_LAND", REAL32, lambda fs, _: fs.px4_disarm_land_s, _field("px4_disarm_land_s")),
    _Spec("MIS_TAKEOFF_ALT", REAL32, lambda fs, _: fs.takeoff_alt_m, _field("takeoff_alt_m", positive=True)),
    _Spec("RTL_RETURN_ALT", REAL32, lambda fs, _: fs.rtl_alt_m, _field("rtl_alt_m")),
    _Spec(
        "GF_MAX_HOR_DIST", REAL32, lambda fs, _: _opt(fs.geofence_radius_m), _fence_limit("geofence_radius_m")
    ),
    _Spec(
        "GF_MAX_VER_DIST",
        REAL32,
        lambda fs, _: _opt(fs.geofence_max_alt_m),
        _fence_limit("geofence_max_alt_m"),
    ),
    _Spec(
        "GF_ACTION",
        INT32,
        lambda fs, _: float(_PX4_GF_ACTION[fs.geofence_action]),
        _enum("geofence_action", _PX4_GF_ACTION),
    ),
    _Spec(
        "MPC_XY_CRUISE", REAL32, lambda fs, _: fs.cruise_speed_m_s, _field("cruise_speed_m_s", positive=True)
    ),
    _Spec("MPC_LAND_SPEED", REAL32, lambda fs, _: fs.land_speed_m_s, _field("land_speed_m_s", positive=True)),
    _Spec(
        "MPC_Z_VEL_MAX_UP", REAL32, lambda fs, _: fs.climb_speed_m_s, _field("climb_speed_m_s", positive=True)
    ),
    _Spec("BAT_LOW_THR", REAL32, lambda fs, _: fs.px4_bat_low_thr, _field("px4_bat_low_thr")),
    _Spec("BAT_CRIT_THR", REAL32, lambda fs, _: fs.px4_bat_crit_thr, _field("px4_bat_crit_thr")),
    _Spec("BAT_EMERGEN_THR", REAL32, lambda fs, _: fs.px4_bat_emergen_thr, _field("px4_bat_emergen_thr")),
    _Spec(
        "COM_LOW_BAT_ACT",
        INT32,
        lambda fs, _: float(fs.px4_low_bat_act),
        _choice("px4_low_bat_act", (0, 2, 3)),
    ),
)

_ARDUPILOT: tuple[_Spec, ...] = (
    _Spec("SYSID_THISMAV", INT16, lambda fs, sid: float(sid)),  # takes effect at reboot
    _Spec(
        "GUID_TIMEOUT",
        REAL32,
        lambda fs, _: fs.ardupilot_guided_timeout_s,
        _field("ardupilot_guided_timeout_s"),
    ),
    _Spec(
        "FS_GCS_ENABLE",
        INT8,
        lambda fs, _: float(_ARDUPILOT_GCS_ACTION[fs.ardupilot_gcs_failsafe]),
        _enum("ardupilot_gcs_failsafe", _ARDUPILOT_GCS_ACTION),
    ),
    _Spec(
        "FS_GCS_TIMEOUT", REAL32, lambda fs, _: fs.ardupilot_gcs_timeout_s, _field("ardupilot_gcs_timeout_s")
    ),
    _Spec(
        "SYSID_MYGCS",
        INT16,
        lambda fs, _: float(fs.ardupilot_gcs_system_id),
        _field("ardupilot_gcs_system_id", whole=True),
    ),
    _Spec("RTL_ALT", INT32, lambda fs, _: fs.rtl_alt_m * 100.0, _field("rtl_alt_m", scale=100.0)),  # cm
    _Spec(
        "FENCE_ENABLE",
        INT8,
        lambda fs, _: 0.0 if fs.geofence_radius_m is None and fs.geofence_max_alt_m is None else 1.0,
    ),  # applied with the two below
    _Spec("FENCE_RADIUS", REAL32, lambda fs, _: _opt(fs.geofence_radius_m)),
    _Spec("FENCE_ALT_MAX", REAL32, lambda fs, _: _opt(fs.geofence_max_alt_m)),
    _Spec(
        "FENCE_ACTION",
        INT8,
        lambda fs, _: float(_ARDUPILOT_FENCE_ACTION[fs.geofence_action]),
        _enum("geofence_action", _ARDUPILOT_FENCE_ACTION),
    ),
    _Spec(
        "WPNAV_SPEED",
        REAL32,
        lambda fs, _: fs.cruise_speed_m_s * 100.0,
        _field("cruise_speed_m_s", scale=100.0, positive=True),
    ),  # cm/s
    _Spec(
        "LAND_SPEED",
        INT16,
        lambda fs, _: round(fs.land_speed_m_s * 100.0),
        _field("land_speed_m_s", scale=100.0, positive=True),
    ),  # cm/s
    _Spec(
        "PILOT_SPEED_UP",
        INT16,
        lambda fs, _: round(fs.climb_speed_m_s * 100.0),
        _field("climb_speed_m_s", scale=100.0, positive=True),
    ),  # cm/s
    _Spec("DISARM_DELAY", INT8, lambda fs, _: fs.disarm_preflight_s, _field("disarm_preflight_s")),
    _Spec(
        "BATT_CAPACITY",
        INT32,
        lambda fs, _: fs.ardupilot_batt_capacity_mah,
        _field("ardupilot_batt_capacity_mah", positive=True),
    ),
    _Spec(
        "BATT_LOW_VOLT", REAL32, lambda fs, _: fs.ardupilot_batt_low_volt, _field("ardupilot_batt_low_volt")
    ),
    _Spec(
        "BATT_CRT_VOLT", REAL32, lambda fs, _: fs.ardupilot_batt_crt_volt, _field("ardupilot_batt_crt_volt")
    ),
    _Spec("BATT_LOW_MAH", REAL32, lambda fs, _: fs.ardupilot_batt_low_mah, _field("ardupilot_batt_low_mah")),
    _Spec("BATT_CRT_MAH", REAL32, lambda fs, _: fs.ardupilot_batt_crt_mah, _field("ardupilot_batt_crt_mah")),
    _Spec(
        "BATT_LOW_TIMER",
        INT8,
        lambda fs, _: fs.ardupilot_batt_low_timer_s,
        _field("ardupilot_batt_low_timer_s"),
    ),
    _Spec(
        "BATT_FS_LOW_ACT",
        INT8,
        lambda fs, _: float(fs.ardupilot_batt_fs_low_act),
        _choice("ardupilot_batt_fs_low_act", _ARDUPILOT_BATT_ACTIONS),
    ),
    _Spec(
        "BATT_FS_CRT_ACT",
        INT8,
        lambda fs, _: float(fs.ardupilot_batt_fs_crt_act),
        _choice("ardupilot_batt_fs_crt_act", _ARDUPILOT_BATT_ACTIONS),
    ),
)

_FENCE = ("FENCE_ENABLE", "FENCE_RADIUS", "FENCE_ALT_MAX")


def _int_bits(value: float) -> int:
    """The int32 a PX4 float field carries bytewise."""
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


def _float_bits(value: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def _float32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def _ardupilot_cast(value: float, kind: int) -> float:
    """``AP_Param::set_float``: + 0.01 away from zero, truncated, clamped to the type's range."""
    if kind == REAL32:
        return _float32(value)
    lo, hi = _INT_RANGE[kind]
    v = value + (0.01 if value >= 0.0 else -0.01)
    return float(int(min(max(v, lo), hi)))


class ParamStore:
    """One vehicle's parameters: values by index, the config they set, and set semantics."""

    def __init__(self, flavour: str, system_id: int, fs: FailsafeConfig, path: Path | None = None) -> None:
        self.px4 = flavour == "px4"
        self.specs = _PX4 if self.px4 else _ARDUPILOT
        self.failsafe = fs
        self.values = [float(s.get(fs, system_id)) for s in self.specs]
        self._index = {s.name: k for k, s in enumerate(self.specs)}
        self.path = path
        self.load_warnings: list[str] = []
        if path is not None and path.exists():
            self._load(path)

    def _load(self, path: Path) -> None:
        """Values kept from an earlier run ("NAME VALUE" lines), applied as sets; a line that
        is not one, or names no parameter of this autopilot, is reported and skipped."""
        try:  # a regular file of at most 1 MiB, strict UTF-8 (swarmctl.files)
            text = read_text_bounded(path, limit_bytes=PARAMS_LIMIT, what="parameter file")
        except FileError as err:
            raise ParamsError(str(err)) from None
        for n, line in enumerate(text.splitlines(), 1):
            words = line.split("#", 1)[0].replace(",", " ").split()
            if not words:
                continue
            try:
                name, value = words[0], float(words[1])
            except (IndexError, ValueError):
                self.load_warnings.append(f"{path}:{n}: expected NAME VALUE")
                continue
            k = self._index.get(name)
            if k is None or not math.isfinite(value):
                self.load_warnings.append(f"{path}:{n}: {name} is not a parameter of this vehicle")
                continue
            kind = self.specs[k].kind
            wire = _float_bits(int(value)) if self.px4 and kind == INT32 else value
            self.set(name, wire, kind, save=False)

    def save(self) -> None:
        if self.path is not None:
            lines = [f"{s.name} {v:.9g}" for s, v in zip(self.specs, self.values, strict=True)]
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(self.path.name + ".tmp")  # replaced whole: never half written
            tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
            os.replace(tmp, self.path)

    def __len__(self) -> int:
        return len(self.specs)

    def find(self, name: str) -> int | None:
        return self._index.get(name)

    def name(self, index: int) -> str:
        return self.specs[index].name

    def wire(self, index: int) -> tuple[str, float, int]:
        """(name, value as the float field carries it, MAV_PARAM_TYPE) for PARAM_VALUE."""
        spec = self.specs[index]
        value = self.values[index]
        if self.px4 and spec.kind == INT32:
            value = _float_bits(int(value))  # PX4 carries integers bit for bit
        return spec.name, value, spec.kind

    def value(self, name: str) -> float:
        return self.values[self._index[name]]

    def set(self, name: str, wire_value: float, wire_kind: int, save: bool = True) -> SetResult:
        """A PARAM_SET of ``name`` (module docstring): store it, apply it, say what to answer."""
        k = self._index.get(name)
        if k is None:
            return SetResult(None)  # the caller answers PARAM_ERROR (PX4) or nothing (ArduPilot)
        spec = self.specs[k]
        if self.px4:
            if wire_kind != spec.kind:
                return SetResult(None)  # PX4: types mismatch, no answer
            value = float(_int_bits(wire_value)) if spec.kind == INT32 else _float32(wire_value)
        else:
            if not math.isfinite(wire_value):
                return SetResult(None)  # AP_Param::set_float ignores it
            value = _ardupilot_cast(wire_value, spec.kind)
        self.values[k] = value
        if save:
            self.save()
        applied = self._apply(spec, value)
        if applied is None:
            return SetResult(k, f"{name}={value:g} stored, not simulated")  # fits a STATUSTEXT
        self.failsafe = applied
        return SetResult(k)

    def _apply(self, spec: _Spec, value: float) -> FailsafeConfig | None:
        fs = self.failsafe
        if spec.name in _FENCE:  # ArduPilot's fence: enabled, radius and ceiling together
            enabled = self.value("FENCE_ENABLE") != 0.0
            radius, ceiling = self.value("FENCE_RADIUS"), self.value("FENCE_ALT_MAX")
            return replace(fs, geofence_radius_m=radius if enabled and radius > 0.0 else None,
                           geofence_max_alt_m=ceiling if enabled and ceiling > 0.0 else None)  # fmt: skip
        if spec.put is None:
            return fs
        return spec.put(fs, value)


def parse_param_id(param_id: Any) -> str:
    """A PARAM_* message's param_id as text (16 bytes, NUL-padded unless all 16 are used)."""
    name = param_id.decode(errors="replace") if isinstance(param_id, bytes) else str(param_id)
    return name.split("\x00", 1)[0]
