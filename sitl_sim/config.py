"""The SITL's configuration: one dataclass tree built by the YAML loader, the CLI and tests.

Owns the schema of a world/config file and its validation, read with
:class:`swarmctl.schema.Section` like mission and experiment files. Every error is a
:class:`~swarmctl.errors.MissionError` naming the offending field (``vehicles[3].flavour``),
so the CLI prints one line. Positions are in the *world* frame: NED metres about
``home`` (the world origin), ground at down = 0.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from swarmctl.errors import FileError, MissionError
from swarmctl.files import KEY_LIMIT, YAML_LIMIT, read_bytes_bounded, read_yaml_bounded
from swarmctl.frames import GeoPoint
from swarmctl.obstacles import Shape, parse_obstacles
from swarmctl.schema import (
    MAX_DISTANCE_M,
    Section,
    check_sequence,
    check_vector3,
    describe,
)
from swarmctl.sitl_settings import (
    ARDUPILOT_GCS_LOSS_ACTIONS,
    FAILSAFE_ACTIONS,
    FAILSAFE_SETTINGS,
    FAULT_SETTINGS,
    PORT_SETTINGS,
    PX4_GCS_LOSS_ACTIONS,
    WORLD_SETTINGS,
    read_settings,
)

__all__ = [
    "FailsafeConfig",
    "FaultConfig",
    "PortsConfig",
    "SimConfig",
    "VehicleConfig",
    "config_from_dict",
    "load_config",
    "read_config_data",
    "read_signing_key",
]

Flavour = Literal["px4", "ardupilot"]
FLAVOURS: tuple[str, ...] = ("px4", "ardupilot")
# FAILSAFE_ACTIONS, PX4_GCS_LOSS_ACTIONS, ARDUPILOT_GCS_LOSS_ACTIONS: swarmctl.sitl_settings,
# whose tables of the file's scalar settings and bounds `swarmctl check` shares.
FAULT_KINDS: tuple[str, ...] = ("link", "gps_noise", "link_silent", "motor_failure", "sensor_failure")
# What sensor_failure can break (SYS_STATUS bits; GNSS also takes the position fix with it).
SENSORS: tuple[str, ...] = ("gps", "mag", "baro", "accel", "gyro")

MAX_WIND_M_S = 100.0     # steady wind, each axis

# The PX4 SITL default (Zurich); ArduPilot's CMAC would do as well.
DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle: identity, autopilot flavour, start position and EKF origin."""

    system_id: int
    flavour: Flavour = "px4"
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Where this vehicle's EKF origin sits in the world frame: its LOCAL_POSITION_NED
    # is relative to that point, as a real vehicle's is relative to where it booted.
    origin_offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FaultConfig:
    """A fault for one vehicle (``vehicle`` = system id) or all (``vehicle`` = None).

    kind ``link``: loss_fraction, latency_ms, jitter_ms on both directions;
    ``gps_noise``: std_m of noise on reported positions, white, or time-correlated
    (first-order Gauss-Markov, stationary std ``std_m``) when ``correlation_s`` > 0;
    ``link_silent`` / ``motor_failure``: from at_s (sim time) on; ``sensor_failure``: the
    ``sensor`` (one of SENSORS) fails from at_s on (at 0: a vehicle that never gets healthy).
    """

    kind: str
    vehicle: int | None = None
    at_s: float = 0.0
    loss_fraction: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    std_m: float = 0.0
    correlation_s: float = 0.0
    sensor: str = "gps"


@dataclass(frozen=True)
class PortsConfig:
    """UDP ports. 0 lets the OS pick (tests); None disables the output."""

    base_port: int = 14540
    shared_port: int | None = None  # all vehicles on one socket sending to this port
    gcs_port: int | None = None  # extra output for QGroundControl (14550)
    target_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"


@dataclass(frozen=True)
class FailsafeConfig:
    """Autopilot parameters that matter for failsafes and automatic phases.

    The defaults are a vehicle prepared for swarmctl (docs/sitl.md lists where they
    differ from the autopilots' own defaults): a dead ground station makes it land.
    """

    px4_offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    px4_offboard_loss_action: str = "land"  # COM_OBL_RC_ACT (PX4's own default: 0 Position)
    # Setpoints streamed for this long before OFFBOARD is accepted. PX4 itself needs one fresh
    # setpoint (younger than COM_OF_LOSS_T: OffboardChecks::checkAndReport), i.e. 0 here; more
    # emulates a stricter companion-computer policy.
    px4_offboard_stream_s: float = 0.0
    # PX4 data link loss: no MAV_TYPE_GCS heartbeat for COM_DL_LOSS_T (an int32, seconds)
    # -> NAV_DLL_ACT, after COM_FAIL_ACT_T in Hold; COM_DLL_EXCEPT lists exempt modes.
    px4_dl_loss_s: int = 10  # COM_DL_LOSS_T
    px4_dl_loss_action: str = "rtl"  # NAV_DLL_ACT (PX4's default 0 disabled; its SITL airframes 2)
    px4_fail_act_s: float = 5.0  # COM_FAIL_ACT_T
    px4_dll_except: int = 0  # COM_DLL_EXCEPT bitmask: 1 mission, 2 auto modes, 4 offboard
    ardupilot_guided_timeout_s: float = 3.0  # GUID_TIMEOUT
    # ArduPilot GCS failsafe: no heartbeat from system SYSID_MYGCS for FS_GCS_TIMEOUT
    # -> FS_GCS_ENABLE's action (in GUIDED, RTL, LAND; pilot-flown modes carry on).
    ardupilot_gcs_failsafe: str = "land"  # FS_GCS_ENABLE (ArduPilot's default 0 disabled)
    ardupilot_gcs_timeout_s: float = 2.0  # FS_GCS_TIMEOUT (ArduPilot's default 5)
    ardupilot_gcs_system_id: int = 255  # SYSID_MYGCS
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    # After touchdown: the land detector's trigger time (PX4 LNDMC_TRIG_TIME, ArduPilot's
    # LAND_DETECTOR_TRIGGER_SEC, both 1 s), then PX4 disarms once landed for COM_DISARM_LAND
    # (Commander::handleAutoDisarm, 2 s by default); ArduPilot's LAND disarms on land_complete.
    land_detect_s: float = 1.0
    px4_disarm_land_s: float = 2.0  # COM_DISARM_LAND
    # Battery failsafe (sitl_sim/battery.py), each autopilot's defaults; set them over PARAM_SET.
    px4_bat_low_thr: float = 0.15  # BAT_LOW_THR
    px4_bat_crit_thr: float = 0.07  # BAT_CRIT_THR
    px4_bat_emergen_thr: float = 0.05  # BAT_EMERGEN_THR
    px4_low_bat_act: int = 0  # COM_LOW_BAT_ACT: 0 warning, 2 land, 3 return at critical / land at emergency
    ardupilot_batt_capacity_mah: float = 3300.0  # BATT_CAPACITY
    ardupilot_batt_low_volt: float = 10.5  # BATT_LOW_VOLT (Copter; the 4S pack here never gets there)
    ardupilot_batt_crt_volt: float = 0.0  # BATT_CRT_VOLT (0 off)
    ardupilot_batt_low_mah: float = 0.0  # BATT_LOW_MAH (0 off)
    ardupilot_batt_crt_mah: float = 0.0  # BATT_CRT_MAH (0 off)
    ardupilot_batt_low_timer_s: float = 10.0  # BATT_LOW_TIMER
    ardupilot_batt_fs_low_act: int = 0  # BATT_FS_LOW_ACT: 0 none, 1 land, 2 RTL, ...
    ardupilot_batt_fs_crt_act: int = 0  # BATT_FS_CRT_ACT
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT, used when NAV_TAKEOFF gives none
    rtl_alt_m: float = 10.0  # above home
    geofence_radius_m: float | None = None
    geofence_max_alt_m: float | None = None
    geofence_action: str = "rtl"
    land_speed_m_s: float = 1.0
    climb_speed_m_s: float = 2.0
    cruise_speed_m_s: float = 5.0


@dataclass(frozen=True)
class SimConfig:
    """Everything a :class:`~sitl_sim.simulator.Simulator` needs."""

    vehicles: tuple[VehicleConfig, ...]
    home: GeoPoint = DEFAULT_HOME
    obstacles: tuple[Shape, ...] = ()
    obstacle_specs: tuple[Mapping[str, Any], ...] = ()
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_gust_std_m_s: float = 0.0
    # The autopilot's velocity loop rejects wind with its integrator (PX4
    # PositionControl::_velocityControl, _vel_int): the wind it has not yet taken out
    # decays with this time constant; 0 = no rejection (the vehicle drifts with the air).
    wind_rejection_s: float = 1.0
    # The GNSS receiver's time to a 3-D fix after boot: until then GPS_RAW_INT reports no fix,
    # SYS_STATUS the GPS unhealthy, and arming is denied (PX4 preflight / ArduPilot prearm).
    gps_lock_s: float = 0.0
    battery_flight_time_s: float = 1800.0  # armed time from full to empty
    speedup: float = 1.0
    sim_rate_hz: float = 50.0
    seed: int = 0
    ports: PortsConfig = field(default_factory=PortsConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    faults: tuple[FaultConfig, ...] = ()
    position_rate_hz: float = 10.0  # LOCAL_POSITION_NED and GLOBAL_POSITION_INT
    collision_distance_m: float = 1.0
    range_sensor_max_m: float = 20.0
    range_sensor_rate_hz: float = 10.0
    time_constant_s: float = 0.3
    max_accel_m_s2: float = 8.0
    max_speed_m_s: float = 20.0
    signing_key: bytes | None = None
    # A directory of per-vehicle parameter files (vehicle<id>.parm, "NAME VALUE" lines, as
    # MAVProxy and PX4's SITL keep them): read at start, rewritten after every PARAM_SET.
    param_dir: Path | None = None

    def __post_init__(self) -> None:
        if not self.vehicles:
            raise MissionError("vehicles", "at least one vehicle is needed")
        seen: set[int] = set()
        for i, v in enumerate(self.vehicles):
            if not 1 <= v.system_id <= 255:
                raise MissionError(f"vehicles[{i}].system_id", f"must be 1..255, got {v.system_id}")
            if v.system_id in seen:
                raise MissionError(f"vehicles[{i}].system_id", f"duplicate system id {v.system_id}")
            seen.add(v.system_id)
            if v.flavour not in FLAVOURS:
                raise MissionError(f"vehicles[{i}].flavour", f"expected px4 or ardupilot, got {v.flavour!r}")
        _positive(self.speedup, "speedup")
        _positive(self.sim_rate_hz, "sim_rate_hz")
        _positive(self.position_rate_hz, "position_rate_hz")
        _positive(self.collision_distance_m, "collision_distance_m")
        _positive(self.range_sensor_max_m, "range_sensor_max_m")
        _positive(self.time_constant_s, "time_constant_s")
        _positive(self.max_accel_m_s2, "max_accel_m_s2")
        _positive(self.max_speed_m_s, "max_speed_m_s")
        if self.range_sensor_rate_hz < 0:
            raise MissionError("range_sensor_rate_hz", "must be >= 0 (0 disables the sensor)")
        if self.failsafe.px4_offboard_loss_action not in FAILSAFE_ACTIONS:
            raise MissionError("failsafe.px4_offboard_loss_action", f"expected one of {FAILSAFE_ACTIONS}")
        if self.failsafe.geofence_action not in FAILSAFE_ACTIONS:
            raise MissionError("failsafe.geofence_action", f"expected one of {FAILSAFE_ACTIONS}")
        _check_gcs_loss(self.failsafe)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise MissionError("signing_key", "must be 32 bytes")
        n_ports = len(self.vehicles)
        p = self.ports
        for name, port in (
            ("base_port", p.base_port),
            ("shared_port", p.shared_port),
            ("gcs_port", p.gcs_port),
        ):
            if port is not None and not 0 <= port <= 65535:
                raise MissionError(f"ports.{name}", f"must be 0..65535, got {port}")
        if p.base_port and p.base_port + n_ports - 1 > 65535:
            raise MissionError("ports.base_port", f"base_port + {n_ports} vehicles exceeds 65535")
        for i, f in enumerate(self.faults):
            if f.kind not in FAULT_KINDS:
                raise MissionError(f"faults[{i}].kind", f"expected one of {FAULT_KINDS}, got {f.kind!r}")
            if f.vehicle is not None and f.vehicle not in seen:
                raise MissionError(f"faults[{i}].vehicle", f"no vehicle with system id {f.vehicle}")
            if not 0.0 <= f.loss_fraction <= 1.0:
                raise MissionError(f"faults[{i}].loss_fraction", "must be in [0, 1]")

    @property
    def system_ids(self) -> tuple[int, ...]:
        return tuple(v.system_id for v in self.vehicles)


def _positive(value: float, name: str) -> None:
    if not (math.isfinite(value) and value > 0):
        raise MissionError(name, f"must be a finite number > 0, got {value!r}")


def _check_gcs_loss(fs: FailsafeConfig) -> None:
    if fs.px4_dl_loss_action not in PX4_GCS_LOSS_ACTIONS:
        raise MissionError("failsafe.px4_dl_loss_action", f"expected one of {PX4_GCS_LOSS_ACTIONS}")
    if fs.ardupilot_gcs_failsafe not in ARDUPILOT_GCS_LOSS_ACTIONS:
        raise MissionError("failsafe.ardupilot_gcs_failsafe", f"expected one of {ARDUPILOT_GCS_LOSS_ACTIONS}")
    if not 1 <= fs.px4_dl_loss_s <= 3600:
        raise MissionError("failsafe.px4_dl_loss_s", f"must be 1..3600, got {fs.px4_dl_loss_s!r}")
    if not 0 <= fs.px4_dll_except <= 31:
        raise MissionError("failsafe.px4_dll_except", f"must be a bitmask 0..31, got {fs.px4_dll_except!r}")
    if not 1 <= fs.ardupilot_gcs_system_id <= 255:
        raise MissionError(
            "failsafe.ardupilot_gcs_system_id", f"must be 1..255, got {fs.ardupilot_gcs_system_id!r}"
        )
    if not (math.isfinite(fs.px4_fail_act_s) and fs.px4_fail_act_s >= 0):
        raise MissionError(
            "failsafe.px4_fail_act_s", f"must be a finite number >= 0, got {fs.px4_fail_act_s!r}"
        )
    _positive(fs.ardupilot_gcs_timeout_s, "failsafe.ardupilot_gcs_timeout_s")


# ------------------------------------------------------------------ layouts


def layout_positions(
    kind: str, count: int, spacing_m: float, field_name: str = "vehicles.layout"
) -> list[tuple[float, float, float]]:
    """Start positions (world NED, on the ground) for ``count`` vehicles."""
    if kind == "grid":
        cols = max(1, math.ceil(math.sqrt(count)))
        return [((i // cols) * spacing_m, (i % cols) * spacing_m, 0.0) for i in range(count)]
    if kind == "line":
        return [(0.0, i * spacing_m, 0.0) for i in range(count)]
    if kind == "circle":
        # Chord between neighbours = spacing_m.
        radius = spacing_m / (2.0 * math.sin(math.pi / count)) if count > 1 else 0.0
        return [
            (radius * math.cos(2 * math.pi * i / count), radius * math.sin(2 * math.pi * i / count), 0.0)
            for i in range(count)
        ]
    raise MissionError(f"{field_name}.type", f"expected grid, line or circle, got {kind!r}")


# ------------------------------------------------------------------ dict / YAML loading


def _section(value: Any, path: str, source: str | None) -> Section:
    """A Section where an absent or null mapping reads as empty: every key takes its default."""
    return Section({} if value is None else value, path, source)


def _sub(sec: Section, key: str) -> Section:
    return _section(sec.raw(key, None), sec.field(key), sec.source)


def read_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 64 hex digits, else SHA-256 of the passphrase.

    The passphrase form matches MAVProxy's ``signing setup`` so one file works for both.
    """
    p = Path(path)
    try:
        raw = read_bytes_bounded(p, limit_bytes=KEY_LIMIT, what="signing key file")
        text = raw.decode("utf-8").strip()
    except FileError as err:
        raise MissionError("signing_key_file", f"cannot read {err}") from None
    except UnicodeDecodeError:
        raise MissionError("signing_key_file", f"{p} is not text: 64 hex digits or a passphrase") from None
    if not text:
        raise MissionError("signing_key_file", f"{p} is empty")
    try:
        if len(text) == 64:
            return bytes.fromhex(text)
    except ValueError:
        pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def _geopoint(r: Section, default: GeoPoint) -> GeoPoint:
    lat = r.number("lat_deg", default.lat_deg, minimum=-90.0, maximum=90.0)
    lon = r.number("lon_deg", default.lon_deg, minimum=-180.0, maximum=180.0)
    alt = r.number("alt_m", default.alt_m, minimum=-500.0, maximum=10_000.0)
    r.finish()
    return GeoPoint(lat, lon, alt)


def _vehicles(value: Any, source: str | None) -> tuple[VehicleConfig, ...]:
    if isinstance(value, Sequence) and not isinstance(value, str):
        out: list[VehicleConfig] = []
        for i, item in enumerate(value):
            r = _section(item, f"vehicles[{i}]", source)
            out.append(
                VehicleConfig(
                    system_id=r.integer("system_id", i + 1, minimum=1, maximum=255),
                    flavour=r.choice("flavour", FLAVOURS, "px4"),  # type: ignore[arg-type]
                    start_ned_m=_position(r, "start_ned_m"),
                    origin_offset_ned_m=_position(r, "origin_offset_ned_m"),
                )
            )
            r.finish()
        return tuple(out)
    r = _section(value, "vehicles", source)
    count = r.integer("count", 1, minimum=1, maximum=255)
    first = r.integer("system_id_start", 1, minimum=1, maximum=255)
    if first + count - 1 > 255:
        r.fail("count", f"system ids {first}..{first + count - 1} exceed 255")
    flavour = r.raw("flavour", None)
    flavours: list[str]
    if flavour is None:
        flavours = ["px4"] * count
    elif isinstance(flavour, str):
        flavours = [flavour] * count
    elif isinstance(flavour, Sequence) and len(flavour) == count:
        flavours = [str(f) for f in flavour]
    else:
        r.fail("flavour", "expected px4, ardupilot, or a list with one entry per vehicle")
    for i, f in enumerate(flavours):
        if f not in FLAVOURS:
            r.fail("flavour", f"entry {i}: expected px4 or ardupilot, got {f!r}")
    lay = _sub(r, "layout")
    kind = lay.choice("type", ("grid", "line", "circle"), "grid")
    spacing = lay.number("spacing_m", 5.0, minimum=1e-3, maximum=1000.0)
    lay.finish()
    offsets = r.raw("origin_offsets_ned_m", None)
    if offsets is not None and (
        not isinstance(offsets, Sequence) or isinstance(offsets, str) or len(offsets) != count
    ):
        r.fail("origin_offsets_ned_m", "expected one [n, e, d] per vehicle")
    r.finish()
    starts = layout_positions(kind, count, spacing)
    out = []
    for i in range(count):
        off = (0.0, 0.0, 0.0)
        if offsets is not None and offsets[i] is not None:
            off = check_vector3(offsets[i], f"{r.field('origin_offsets_ned_m')}[{i}]", source, allow_two=True)
            _bounded(off, f"{r.field('origin_offsets_ned_m')}[{i}]", source)
        out.append(VehicleConfig(first + i, flavours[i], starts[i], off))  # type: ignore[arg-type]
    return tuple(out)


def _position(r: Section, key: str) -> tuple[float, float, float]:
    value = r.vector3(key, (0.0, 0.0, 0.0), allow_two=True)
    _bounded(value, r.field(key), r.source)
    return value


def _bounded(value: tuple[float, float, float], field_name: str, source: str | None) -> None:
    for i, x in enumerate(value):
        if abs(x) > MAX_DISTANCE_M:
            raise MissionError(
                f"{field_name}[{i}]", f"must be within ±{MAX_DISTANCE_M:g} m, got {x:g}", source
            )


def config_from_dict(data: Any, source: str | None = None, base_dir: Path | None = None) -> SimConfig:
    """Build a :class:`SimConfig` from the documented dict form (see docs/sitl.md)."""
    if data is not None and not isinstance(data, Mapping):
        raise MissionError("(top level)", f"expected a mapping, got {describe(data)}", source)
    top = _section(data, "", source)
    try:
        home = _geopoint(_sub(top, "home"), DEFAULT_HOME)
        if "vehicles" not in top.data:
            top.fail("vehicles", "required")
        vehicles = _vehicles(top.raw("vehicles", None), source)
        specs = top.raw("obstacles", None)
        shapes = tuple(parse_obstacles(specs)) if specs is not None else ()
        pr = _sub(top, "ports")
        ports = PortsConfig(**read_settings(pr, PORT_SETTINGS, PortsConfig()))
        pr.finish()
        fr = _sub(top, "failsafe")
        failsafe = FailsafeConfig(**read_settings(fr, FAILSAFE_SETTINGS, FailsafeConfig()))
        fr.finish()
        faults = []
        # null, [] (or any other empty value) means no faults
        raw_faults = check_sequence(top.raw("faults", None) or [], top.field("faults"), source)
        for i, item in enumerate(raw_faults):
            fa = _section(item, f"faults[{i}]", source)
            faults.append(
                FaultConfig(
                    kind=fa.choice("kind", FAULT_KINDS),
                    vehicle=fa.optional_integer("vehicle", minimum=1, maximum=255),
                    sensor=fa.choice("sensor", SENSORS, "gps"),
                    **read_settings(fa, FAULT_SETTINGS, FaultConfig("link")),
                )
            )
            fa.finish()
        key: bytes | None = None
        key_file = top.raw("signing_key_file", None)
        if key_file is not None:
            if not isinstance(key_file, str) or not key_file:
                top.fail("signing_key_file", f"expected a file name, got {describe(key_file)}")
            kp = Path(key_file)
            if not kp.is_absolute() and base_dir is not None:
                kp = base_dir / kp
            key = read_signing_key(kp)
        param_dir: Path | None = None
        raw_dir = top.raw("param_dir", None)
        if raw_dir is not None:
            if not isinstance(raw_dir, str) or not raw_dir:
                top.fail("param_dir", "expected a directory path")
            param_dir = Path(raw_dir)
            if not param_dir.is_absolute() and base_dir is not None:
                param_dir = base_dir / param_dir
        scalars = read_settings(top, WORLD_SETTINGS, SimConfig(vehicles=vehicles))
        cfg = SimConfig(
            vehicles=vehicles,
            home=home,
            obstacles=shapes,
            obstacle_specs=tuple(specs or ()),
            wind_ned_m_s=_wind(top),
            ports=ports,
            failsafe=failsafe,
            faults=tuple(faults),
            signing_key=key,
            param_dir=param_dir,
            **scalars,
        )
        top.finish()
    except MissionError as err:
        if err.source is None and source is not None:
            raise MissionError(err.field, err.reason, source) from None
        raise
    return cfg


def _wind(top: Section) -> tuple[float, float, float]:
    wind = top.vector3("wind_ned_m_s", (0.0, 0.0, 0.0), allow_two=True)
    for i, w in enumerate(wind):
        if abs(w) > MAX_WIND_M_S:
            raise MissionError(f"{top.field('wind_ned_m_s')}[{i}]",
                               f"must be within ±{MAX_WIND_M_S:g} m/s, got {w:g}", top.source)
    return wind


def read_config_data(path: str | Path) -> dict[str, Any]:
    """The parsed YAML of a world/config file, not yet validated: a regular file of at
    most 4 MiB, strict UTF-8, nested at most 64 deep, not empty, a mapping at the top."""
    p = Path(path)
    data = read_yaml_bounded(p, what="SITL config file", limit_bytes=YAML_LIMIT)
    if data is None:
        raise MissionError("file", "is empty; a config file needs at least `vehicles` (docs/sitl.md)", str(p))
    if not isinstance(data, Mapping):
        raise MissionError("(top level)", f"expected a mapping, got {describe(data)}", str(p))
    return dict(data)


def load_config(path: str | Path) -> SimConfig:
    """Read a YAML world/config file; one-line MissionError on any problem."""
    p = Path(path)
    return config_from_dict(read_config_data(p), str(p), p.parent)
