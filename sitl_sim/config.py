"""The SITL's configuration: one dataclass tree built by the YAML loader, the CLI and tests.

Owns the schema of a world/config file and its validation. Every error is a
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

import yaml

from swarmctl.errors import MissionError
from swarmctl.frames import GeoPoint
from swarmctl.obstacles import Shape, parse_obstacles

__all__ = [
    "FailsafeConfig",
    "FaultConfig",
    "PortsConfig",
    "SimConfig",
    "VehicleConfig",
    "config_from_dict",
    "load_config",
    "read_signing_key",
]

Flavour = Literal["px4", "ardupilot"]
FLAVOURS: tuple[str, ...] = ("px4", "ardupilot")
FAILSAFE_ACTIONS: tuple[str, ...] = ("hold", "land", "rtl")
FAULT_KINDS: tuple[str, ...] = ("link", "gps_noise", "link_silent", "motor_failure")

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
    ``gps_noise``: std_m of white noise on reported positions;
    ``link_silent`` / ``motor_failure``: from at_s (sim time) on.
    """

    kind: str
    vehicle: int | None = None
    at_s: float = 0.0
    loss_fraction: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    std_m: float = 0.0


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
    """Autopilot parameters that matter for failsafes and automatic phases."""

    px4_offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    px4_offboard_loss_action: str = "hold"  # COM_OBL_RC_ACT
    px4_offboard_stream_s: float = 1.0  # setpoints needed before OFFBOARD is accepted
    ardupilot_guided_timeout_s: float = 3.0  # GUID_TIMEOUT
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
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


class _Reader:
    """Typed access to one mapping of the file, naming fields in errors."""

    def __init__(self, data: Any, path: str, source: str | None) -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise MissionError(path or "(top level)", f"expected a mapping, got {data!r}", source)
        self.data = data
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def err(self, key: str, reason: str) -> MissionError:
        return MissionError(self.name(key), reason, self.source)

    def get(self, key: str) -> Any:
        self.used.add(key)
        return self.data.get(key)

    def number(self, key: str, default: float | None, *, minimum: float | None = None) -> float | None:
        v = self.get(key)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise self.err(key, f"expected a finite number, got {v!r}")
        if minimum is not None and float(v) < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        return float(v)

    def req_number(self, key: str, default: float, *, minimum: float | None = None) -> float:
        v = self.number(key, default, minimum=minimum)
        assert v is not None
        return v

    def integer(self, key: str, default: int | None, lo: int = 0, hi: int = 65535) -> int | None:
        v = self.get(key)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise self.err(key, f"expected an integer in {lo}..{hi}, got {v!r}")
        return v

    def string(self, key: str, default: str, choices: Sequence[str]) -> str:
        v = self.get(key)
        if v is None:
            return default
        if v not in choices:
            raise self.err(key, f"expected one of {list(choices)}, got {v!r}")
        return str(v)

    def vector(
        self, key: str, default: tuple[float, ...], lengths: tuple[int, ...] = (3,)
    ) -> tuple[float, float, float]:
        v = self.get(key)
        if v is None:
            vals = list(default)
        else:
            if not isinstance(v, Sequence) or isinstance(v, str) or len(v) not in lengths:
                raise self.err(key, f"expected a list of {' or '.join(map(str, lengths))} numbers, got {v!r}")
            vals = []
            for x in v:
                if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(float(x)):
                    raise self.err(key, f"expected finite numbers, got {v!r}")
                vals.append(float(x))
        while len(vals) < 3:
            vals.append(0.0)
        return (vals[0], vals[1], vals[2])

    def sub(self, key: str) -> _Reader:
        return _Reader(self.get(key), self.name(key), self.source)

    def finish(self) -> None:
        unknown = sorted(set(map(str, self.data)) - self.used)
        if unknown:
            raise self.err(unknown[0], "unknown key")


def read_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 64 hex digits, else SHA-256 of the passphrase.

    The passphrase form matches MAVProxy's ``signing setup`` so one file works for both.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as err:
        raise MissionError("signing_key_file", f"cannot read {p}: {err}") from None
    if not text:
        raise MissionError("signing_key_file", f"{p} is empty")
    try:
        if len(text) == 64:
            return bytes.fromhex(text)
    except ValueError:
        pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def _geopoint(r: _Reader, default: GeoPoint) -> GeoPoint:
    lat = r.req_number("lat_deg", default.lat_deg)
    lon = r.req_number("lon_deg", default.lon_deg)
    alt = r.req_number("alt_m", default.alt_m)
    r.finish()
    if not -90 <= lat <= 90:
        raise r.err("lat_deg", f"outside [-90, 90]: {lat}")
    if not -180 <= lon <= 180:
        raise r.err("lon_deg", f"outside [-180, 180]: {lon}")
    return GeoPoint(lat, lon, alt)


def _vehicles(value: Any, source: str | None) -> tuple[VehicleConfig, ...]:
    if isinstance(value, Sequence) and not isinstance(value, str):
        out: list[VehicleConfig] = []
        for i, item in enumerate(value):
            r = _Reader(item, f"vehicles[{i}]", source)
            sid = r.integer("system_id", i + 1, 1, 255)
            assert sid is not None
            out.append(
                VehicleConfig(
                    system_id=sid,
                    flavour=r.string("flavour", "px4", FLAVOURS),  # type: ignore[arg-type]
                    start_ned_m=r.vector("start_ned_m", (0.0, 0.0, 0.0), (2, 3)),
                    origin_offset_ned_m=r.vector("origin_offset_ned_m", (0.0, 0.0, 0.0), (2, 3)),
                )
            )
            r.finish()
        return tuple(out)
    r = _Reader(value, "vehicles", source)
    count = r.integer("count", 1, 1, 255)
    assert count is not None
    first = r.integer("system_id_start", 1, 1, 255)
    assert first is not None
    if first + count - 1 > 255:
        raise r.err("count", f"system ids {first}..{first + count - 1} exceed 255")
    flavour = r.get("flavour")
    flavours: list[str]
    if flavour is None:
        flavours = ["px4"] * count
    elif isinstance(flavour, str):
        flavours = [flavour] * count
    elif isinstance(flavour, Sequence) and len(flavour) == count:
        flavours = [str(f) for f in flavour]
    else:
        raise r.err("flavour", "expected px4, ardupilot, or a list with one entry per vehicle")
    for i, f in enumerate(flavours):
        if f not in FLAVOURS:
            raise r.err("flavour", f"entry {i}: expected px4 or ardupilot, got {f!r}")
    lay = r.sub("layout")
    kind = lay.string("type", "grid", ("grid", "line", "circle"))
    spacing = lay.req_number("spacing_m", 5.0, minimum=1e-3)
    lay.finish()
    offsets = r.get("origin_offsets_ned_m")
    if offsets is not None and (not isinstance(offsets, Sequence) or len(offsets) != count):
        raise r.err("origin_offsets_ned_m", "expected one [n, e, d] per vehicle")
    r.finish()
    starts = layout_positions(kind, count, spacing)
    out = []
    for i in range(count):
        off = (0.0, 0.0, 0.0)
        if offsets is not None:
            rr = _Reader({"o": offsets[i]}, f"vehicles.origin_offsets_ned_m[{i}]", source)
            off = rr.vector("o", (0.0, 0.0, 0.0), (2, 3))
        out.append(VehicleConfig(first + i, flavours[i], starts[i], off))  # type: ignore[arg-type]
    return tuple(out)


def config_from_dict(data: Any, source: str | None = None, base_dir: Path | None = None) -> SimConfig:
    """Build a :class:`SimConfig` from the documented dict form (see docs/sitl.md)."""
    top = _Reader(data, "", source)
    try:
        home = _geopoint(top.sub("home"), DEFAULT_HOME)
        if "vehicles" not in top.data:
            raise MissionError("vehicles", "required", source)
        vehicles = _vehicles(top.get("vehicles"), source)
        specs = top.get("obstacles")
        shapes = tuple(parse_obstacles(specs)) if specs is not None else ()
        pr = top.sub("ports")
        shared = pr.integer("shared_port", None)
        gcs = pr.integer("gcs_port", None)
        base = pr.integer("base_port", 14540)
        assert base is not None
        target_host = pr.get("target_host") or "127.0.0.1"
        bind_host = pr.get("bind_host") or "127.0.0.1"
        for host_key, host in (("target_host", target_host), ("bind_host", bind_host)):
            if not isinstance(host, str):
                raise pr.err(host_key, f"expected a host name or address, got {host!r}")
        ports = PortsConfig(
            base_port=base, shared_port=shared, gcs_port=gcs, target_host=target_host, bind_host=bind_host
        )
        pr.finish()
        fr = top.sub("failsafe")
        d = FailsafeConfig()
        failsafe = FailsafeConfig(
            px4_offboard_loss_s=fr.req_number("px4_offboard_loss_s", d.px4_offboard_loss_s, minimum=0.0),
            px4_offboard_loss_action=fr.string(
                "px4_offboard_loss_action", d.px4_offboard_loss_action, FAILSAFE_ACTIONS
            ),
            px4_offboard_stream_s=fr.req_number(
                "px4_offboard_stream_s", d.px4_offboard_stream_s, minimum=0.0
            ),
            ardupilot_guided_timeout_s=fr.req_number(
                "ardupilot_guided_timeout_s", d.ardupilot_guided_timeout_s, minimum=0.0
            ),
            disarm_preflight_s=fr.req_number("disarm_preflight_s", d.disarm_preflight_s, minimum=0.0),
            takeoff_alt_m=fr.req_number("takeoff_alt_m", d.takeoff_alt_m, minimum=0.1),
            rtl_alt_m=fr.req_number("rtl_alt_m", d.rtl_alt_m, minimum=0.0),
            geofence_radius_m=fr.number("geofence_radius_m", None, minimum=0.0),
            geofence_max_alt_m=fr.number("geofence_max_alt_m", None, minimum=0.0),
            geofence_action=fr.string("geofence_action", d.geofence_action, FAILSAFE_ACTIONS),
        )
        fr.finish()
        faults = []
        raw_faults = top.get("faults") or []
        if not isinstance(raw_faults, Sequence) or isinstance(raw_faults, str):
            raise MissionError("faults", "expected a list", source)
        for i, item in enumerate(raw_faults):
            fa = _Reader(item, f"faults[{i}]", source)
            faults.append(
                FaultConfig(
                    kind=fa.string("kind", "", FAULT_KINDS),
                    vehicle=fa.integer("vehicle", None, 1, 255),
                    at_s=fa.req_number("at_s", 0.0, minimum=0.0),
                    loss_fraction=fa.req_number("loss_fraction", 0.0, minimum=0.0),
                    latency_ms=fa.req_number("latency_ms", 0.0, minimum=0.0),
                    jitter_ms=fa.req_number("jitter_ms", 0.0, minimum=0.0),
                    std_m=fa.req_number("std_m", 0.0, minimum=0.0),
                )
            )
            fa.finish()
        key: bytes | None = None
        key_file = top.get("signing_key_file")
        if key_file is not None:
            kp = Path(str(key_file))
            if not kp.is_absolute() and base_dir is not None:
                kp = base_dir / kp
            key = read_signing_key(kp)
        seed = top.integer("seed", 0, 0, 2**31 - 1)
        assert seed is not None
        cfg = SimConfig(
            vehicles=vehicles,
            home=home,
            obstacles=shapes,
            obstacle_specs=tuple(specs or ()),
            wind_ned_m_s=top.vector("wind_ned_m_s", (0.0, 0.0, 0.0), (2, 3)),
            wind_gust_std_m_s=top.req_number("wind_gust_std_m_s", 0.0, minimum=0.0),
            speedup=top.req_number("speedup", 1.0),
            sim_rate_hz=top.req_number("sim_rate_hz", 50.0),
            seed=seed,
            ports=ports,
            failsafe=failsafe,
            faults=tuple(faults),
            position_rate_hz=top.req_number("position_rate_hz", 10.0),
            collision_distance_m=top.req_number("collision_distance_m", 1.0),
            range_sensor_max_m=top.req_number("range_sensor_max_m", 20.0),
            range_sensor_rate_hz=top.req_number("range_sensor_rate_hz", 10.0, minimum=0.0),
            time_constant_s=top.req_number("time_constant_s", 0.3),
            max_accel_m_s2=top.req_number("max_accel_m_s2", 8.0),
            max_speed_m_s=top.req_number("max_speed_m_s", 20.0),
            signing_key=key,
        )
        top.finish()
    except MissionError as err:
        if err.source is None and source is not None:
            raise MissionError(err.field, err.reason, source) from None
        raise
    return cfg


def load_config(path: str | Path) -> SimConfig:
    """Read a YAML world/config file; one-line MissionError on any problem."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MissionError("(file)", f"cannot read: {err}", str(p)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "(file)"
        raise MissionError(where, f"invalid YAML: {getattr(err, 'problem', err)}", str(p)) from None
    return config_from_dict(data, str(p), p.parent)
