"""Mission validation: a parsed YAML document (plain dicts and lists) -> :class:`Mission`.

This module owns every rule a mission must satisfy, section by section, and the
cross-checks between sections (duplicate ids, shared links, geofence against
waypoints and altitudes). The first mistake found raises one
:class:`~swarmctl.errors.MissionError` naming the field path and the reason; nothing
is returned half-built.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, cast

import numpy as np

from swarmctl.errors import MissionError, ParamsError
from swarmctl.flocking.params import FixedWeights, FlockParams
from swarmctl.frames import GeoPoint, ned_from_geodetic
from swarmctl.mission._reader import (
    MISSING,
    Section,
    check_number,
    check_sequence,
    describe,
    fail,
    suggestion,
)
from swarmctl.mission.schema import (
    AUTOPILOTS,
    END_ACTIONS,
    FENCE_ACTIONS,
    PHASES,
    SCHEMES,
    FailsafeSpec,
    FlockingSpec,
    GeofenceSpec,
    GroundStationSpec,
    LinkUrl,
    LogSpec,
    Mission,
    MqttSpec,
    PhaseLimit,
    PhasesSpec,
    SitlFault,
    SitlSpec,
    SitlVehicle,
    VehicleSpec,
    Waypoint,
)
from swarmctl.obstacles import Polygon, Shape, parse_obstacles

__all__ = ["parse_link_url", "parse_mission"]

# Real-quadcopter defaults (metres, m/s): see docs/mission-format.md.
DEFAULT_PERCEPTION_M = 12.0
DEFAULT_RANGE_M = 8.0
DEFAULT_D_MIN_RATIO = 0.4
DEFAULT_MAX_SPEED_M_S = 3.0
DEFAULT_SERIAL_BAUD = 57600

_TOP_LEVEL_EXTRA = ("description",)


def parse_mission(data: Any, source: str | Path | None = None) -> Mission:
    """Validate a parsed mission document; raise MissionError on the first mistake."""
    src = None if source is None else str(source)
    base_dir = Path(source).parent if source is not None else Path.cwd()
    top = Section(data, "", src)

    default_name = Path(source).stem if source is not None else "mission"
    name = top.string("name", default_name)
    if top.has("description"):
        top.string("description", non_empty=False)
    origin = _geo_point(top.section("origin", required=True), require_alt=True)
    altitude_m = top.number("altitude_m", 10.0, minimum=0.0, exclusive_minimum=True)
    if altitude_m > 1000.0:
        top.fail("altitude_m", f"must be at most 1000, got {altitude_m:g}")
    default_autopilot = top.choice("autopilot", AUTOPILOTS, "px4")
    default_radius_m = top.number("arrival_radius_m", 5.0, minimum=0.0, exclusive_minimum=True)
    control_rate_hz = top.number("control_rate_hz", 20.0, minimum=2.0, exclusive_minimum=True)
    if control_rate_hz > 100.0:
        top.fail("control_rate_hz", f"must be at most 100, got {control_rate_hz:g}")

    ground_station = _ground_station(top.section("ground_station"))
    vehicles, entry_of = _vehicles(
        top.sequence("vehicles"), src, base_dir, default_autopilot, altitude_m
    )
    waypoints = _waypoints(top.sequence("waypoints"), src, origin, default_radius_m)
    obstacles = _obstacles(top.raw("obstacles", None), "obstacles", src)
    flocking = _flocking(top.section("flocking"))
    failsafe = _failsafe(top.section("failsafe"))
    geofence = _geofence(top.section("geofence"), origin)
    end = top.choice("end", END_ACTIONS, "land")
    phases = _phases(top.section("phases"))
    mqtt = _mqtt(top.section("mqtt"), name, control_rate_hz)
    log = _log(top.section("log"))
    sitl = _sitl(top.section("sitl"), vehicles, obstacles, src)
    top.finish(_TOP_LEVEL_EXTRA)

    mission = Mission(
        name=name,
        source=None if source is None else Path(source),
        origin=origin,
        altitude_m=altitude_m,
        vehicles=vehicles,
        waypoints=waypoints,
        flocking=flocking,
        obstacles=obstacles,
        control_rate_hz=control_rate_hz,
        failsafe=failsafe,
        geofence=geofence,
        end=cast(Any, end),
        phases=phases,
        ground_station=ground_station,
        mqtt=mqtt,
        log=log,
        sitl=sitl,
    )
    _cross_check(mission, entry_of, src)
    return mission


# --- origin and positions ----------------------------------------------------------------


def _geo_point(sec: Section | None, *, require_alt: bool) -> GeoPoint:
    assert sec is not None
    lat = sec.number("lat_deg", minimum=-90.0, maximum=90.0)
    lon = sec.number("lon_deg", minimum=-180.0, maximum=180.0)
    alt = sec.number("alt_m", MISSING if require_alt else 0.0, minimum=-500.0, maximum=10000.0)
    sec.finish()
    return GeoPoint(lat, lon, alt)


def _position_ne(value: Any, field: str, src: str | None, origin: GeoPoint) -> tuple[float, float]:
    """[north, east], {north_m, east_m} or {lat_deg, lon_deg} -> (north_m, east_m)."""
    if isinstance(value, Mapping):
        sec = Section(value, field, src)
        ne = _position_from_section(sec, origin)
        sec.finish()
        return ne
    return _pair(value, field, src)


def _position_from_section(sec: Section, origin: GeoPoint) -> tuple[float, float]:
    by_ne = "north_m" in sec.data or "east_m" in sec.data
    by_geo = "lat_deg" in sec.data or "lon_deg" in sec.data
    if by_ne and by_geo:
        sec.fail("lat_deg", "give either north_m/east_m or lat_deg/lon_deg, not both")
    if by_geo:
        lat = sec.number("lat_deg", minimum=-90.0, maximum=90.0)
        lon = sec.number("lon_deg", minimum=-180.0, maximum=180.0)
        ned = ned_from_geodetic(lat, lon, origin.alt_m, origin)
        return float(ned[0]), float(ned[1])
    return sec.number("north_m"), sec.number("east_m")


def _pair(value: Any, field: str, src: str | None) -> tuple[float, float]:
    seq = check_sequence(value, field, src)
    if len(seq) != 2:
        fail(field, f"expected [north_m, east_m], got a list of {len(seq)}", src)
    return (
        check_number(seq[0], f"{field}[0]", src),
        check_number(seq[1], f"{field}[1]", src),
    )


# --- links and vehicles ------------------------------------------------------------------

_HOST_PORT = re.compile(r"^(?P<host>\[[0-9a-fA-F:]+\]|[^:/\s]*):(?P<port>\d+)$")
_SCHEME_ALIASES = {"udp": "udpin", "tcpout": "tcp"}


def parse_link_url(text: Any, field: str = "url", source: str | None = None) -> LinkUrl:
    """Parse ``udpin://host:port``, ``udpout://``, ``tcp://``, ``tcpin://``, ``serial:///dev/x:baud``."""
    if not isinstance(text, str):
        fail(field, f"expected a URL string, got {describe(text)}", source)
    scheme, sep, rest = text.strip().partition("://")
    scheme = _SCHEME_ALIASES.get(scheme.lower(), scheme.lower())
    if not sep or scheme not in ("udpin", "udpout", "tcp", "tcpin", "serial"):
        fail(
            field,
            f"expected udpin://HOST:PORT, udpout://HOST:PORT, tcp://HOST:PORT, tcpin://HOST:PORT "
            f"or serial:///dev/DEVICE[:BAUD], got {text!r}",
            source,
        )
    if scheme == "serial":
        device, baud = rest, DEFAULT_SERIAL_BAUD
        head, colon, tail = rest.rpartition(":")
        if colon and tail.isdigit():
            device, baud = head, int(tail)
        if not device:
            fail(field, f"serial URL needs a device, e.g. serial:///dev/ttyUSB0:57600, got {text!r}",
                 source)
        if baud <= 0:
            fail(field, f"baud rate must be positive, got {baud}", source)
        return LinkUrl("serial", f"serial://{device}:{baud}", device=device, baud=baud)
    match = _HOST_PORT.match(rest)
    if match is None:
        fail(field, f"expected {scheme}://HOST:PORT, got {text!r}", source)
    host = match["host"].strip("[]").lower()
    port = int(match["port"])
    if not host:
        if scheme in ("udpin", "tcpin"):
            host = "0.0.0.0"
        else:
            fail(field, f"{scheme} needs a host to send to, got {text!r}", source)
    if not 1 <= port <= 65535:
        fail(field, f"port must be in 1..65535, got {port}", source)
    shown = f"[{host}]" if ":" in host else host
    return LinkUrl(cast(Any, scheme), f"{scheme}://{shown}:{port}", host=host, port=port)


_PLACEHOLDER = re.compile(r"\{([^{}]*)\}")


def _expand(template: str, field: str, src: str | None, values: Mapping[str, int]) -> str:
    for name in _PLACEHOLDER.findall(template):
        if name not in values:
            known = ", ".join("{" + k + "}" for k in values)
            fail(field, f"unknown placeholder {{{name}}} (use {known})", src)
    return template.format(**values)


def _vehicles(
    entries: Sequence[Any],
    src: str | None,
    base_dir: Path,
    default_autopilot: str,
    altitude_m: float,
) -> tuple[tuple[VehicleSpec, ...], tuple[int, ...]]:
    """The vehicles, and for each the index of the list entry it came from (``count``)."""
    if not entries:
        fail("vehicles", "at least one vehicle is required", src)
    out: list[VehicleSpec] = []
    entry_of: list[int] = []
    for index, entry in enumerate(entries):
        path = f"vehicles[{index}]"
        sec = Section(entry, path, src)
        count = sec.integer("count", 1, minimum=1, maximum=1000)
        id_template = sec.string("id")
        url_template = sec.string("url")
        port_base = sec.integer("port", 0, minimum=1, maximum=65535) if sec.has("port") else None
        if "{port}" in url_template and port_base is None:
            sec.fail("port", "required when the url uses {port}")
        system_id_base = sec.integer("system_id", minimum=1, maximum=254)
        if system_id_base + count - 1 > 254:
            sec.fail("system_id", f"system ids {system_id_base}..{system_id_base + count - 1} "
                     "exceed 254")
        component_id = sec.integer("component_id", 1, minimum=1, maximum=255)
        autopilot = sec.choice("autopilot", AUTOPILOTS, default_autopilot)
        vehicle_alt = sec.number("altitude_m", altitude_m, minimum=0.0, exclusive_minimum=True)
        if sec.has("signing_key"):
            sec.fail("signing_key", "inline keys are not allowed; use signing_key_file or "
                     "signing_key_env")
        key, key_source = _signing_key(sec, base_dir)
        sec.finish()
        if count > 1 and not ("{i}" in id_template or "{n}" in id_template):
            sec.fail("id", "with count > 1 the id needs {i} or {n} to tell vehicles apart")
        for i in range(count):
            values = {"i": i, "n": i + 1}
            if port_base is not None:
                values["port"] = port_base + i
            vid = _expand(id_template, f"{path}.id", src, values)
            if not re.fullmatch(r"[A-Za-z0-9_.-]+", vid):
                fail(f"{path}.id", f"use letters, digits, '_', '-' or '.', got {vid!r}", src)
            url = _expand(url_template, f"{path}.url", src, values)
            link = parse_link_url(url, f"{path}.url", src)
            out.append(
                VehicleSpec(
                    id=vid,
                    url=link.url,
                    link=link,
                    system_id=system_id_base + i,
                    component_id=component_id,
                    autopilot=cast(Any, autopilot),
                    altitude_m=vehicle_alt,
                    signing_key=key,
                    signing_key_source=key_source,
                )
            )
            entry_of.append(index)
    _check_vehicle_identities(out, entry_of, src)
    return tuple(out), tuple(entry_of)


def _signing_key(sec: Section, base_dir: Path) -> tuple[bytes | None, str | None]:
    has_file, has_env = sec.has("signing_key_file"), sec.has("signing_key_env")
    if has_file and has_env:
        sec.fail("signing_key_env", "give signing_key_file or signing_key_env, not both")
    if has_file:
        path = Path(os.path.expanduser(sec.string("signing_key_file")))
        if not path.is_absolute():
            path = base_dir / path
        try:
            raw = path.read_bytes()
        except OSError as err:
            sec.fail("signing_key_file", f"cannot read {path}: {err.strerror or err}")
        return _decode_key(raw, sec, "signing_key_file"), f"file:{path}"
    if has_env:
        name = sec.string("signing_key_env")
        value = os.environ.get(name)
        if value is None:
            sec.fail("signing_key_env", f"environment variable {name} is not set")
        return _decode_key(value.encode(), sec, "signing_key_env"), f"env:{name}"
    return None, None


def _decode_key(raw: bytes, sec: Section, key: str) -> bytes:
    """A MAVLink 2 signing key (32 bytes): 64 hex digits, else SHA-256 of a passphrase.

    The passphrase form is MAVProxy's ``signing setup`` and the bundled SITL's, so one
    key file serves the controller, the SITL and MAVProxy.
    """
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        sec.fail(key, "a signing key must be text: 64 hex digits or a passphrase")
    if not text:
        sec.fail(key, "the signing key is empty")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def _check_vehicle_identities(
    vehicles: Sequence[VehicleSpec], entry_of: Sequence[int], src: str | None
) -> None:
    seen_ids: dict[str, int] = {}
    seen_sysids: dict[int, str] = {}
    listen_ports: dict[tuple[str, int], tuple[str, str]] = {}   # (proto, port) -> (url, id)
    devices: dict[str, tuple[str, str]] = {}
    for v, index in zip(vehicles, entry_of, strict=True):
        path = f"vehicles[{index}]"
        if v.id in seen_ids:
            fail(f"{path}.id", f"duplicate vehicle id {v.id!r} (also vehicles[{seen_ids[v.id]}])",
                 src)
        seen_ids[v.id] = index
        if v.system_id in seen_sysids:
            other = seen_sysids[v.system_id]
            fail(f"{path}.system_id", f"system id {v.system_id} of {v.id!r} is already used by "
                 f"{other!r}; system ids must be unique in the swarm", src)
        seen_sysids[v.system_id] = v.id
        link = v.link
        if link.listens:
            assert link.port is not None
            proto = "udp" if link.scheme == "udpin" else "tcp"
            prior = listen_ports.get((proto, link.port))
            if prior is not None and prior[0] != v.url:
                fail(f"{path}.url", f"{v.url} listens on the same port as {prior[0]} "
                     f"(vehicle {prior[1]!r}); vehicles sharing a link must use the same URL", src)
            listen_ports.setdefault((proto, link.port), (v.url, v.id))
        if link.scheme == "serial":
            assert link.device is not None
            prior = devices.get(link.device)
            if prior is not None and prior[0] != v.url:
                fail(f"{path}.url", f"{v.url} opens the same device as {prior[0]} "
                     f"(vehicle {prior[1]!r}) with different settings", src)
            devices.setdefault(link.device, (v.url, v.id))


# --- waypoints and obstacles ---------------------------------------------------------------


def _waypoints(
    entries: Sequence[Any], src: str | None, origin: GeoPoint, default_radius_m: float
) -> tuple[Waypoint, ...]:
    if not entries:
        fail("waypoints", "at least one waypoint is required", src)
    out: list[Waypoint] = []
    for index, entry in enumerate(entries):
        path = f"waypoints[{index}]"
        if not isinstance(entry, Mapping):
            north, east = _pair(entry, path, src)
            out.append(Waypoint(north, east, default_radius_m))
            continue
        sec = Section(entry, path, src)
        north, east = _position_from_section(sec, origin)
        radius = sec.number("arrival_radius_m", default_radius_m, minimum=0.0,
                            exclusive_minimum=True)
        name = sec.string("name", f"wp{index}")
        sec.finish()
        out.append(Waypoint(north, east, radius, name))
    return tuple(out)


def _obstacles(specs: Any, field: str, src: str | None) -> tuple[Shape, ...]:
    try:
        return tuple(parse_obstacles(specs, field))
    except MissionError as err:
        # obstacles.py does not know the file; add it so the line names the source.
        raise MissionError(err.field, err.reason, src) from None


# --- flocking --------------------------------------------------------------------------------

# mission key -> FlockParams field; lengths in metres, speeds in m/s
_FLOCK_KEYS = {
    "perception_radius_m": "perception_radius",
    "separation_range_m": "separation_range",
    "avoidance_range_m": "avoidance_range",
    "ideal_neighbours": "ideal_neighbours",
    "d_min_m": "d_min",
    "max_speed_m_s": "max_speed",
    "min_speed_m_s": "min_speed",
    "min_speed_reset_m_s": "min_speed_reset",
    "separation_factor": "separation_factor",
    "avoidance_factor": "avoidance_factor",
}


def _flocking(sec: Section | None) -> FlockingSpec:
    if sec is None:
        sec = Section({}, "flocking", None)
    scheme = sec.choice("scheme", SCHEMES, "adaptive")
    values: dict[str, Any] = {
        "perception_radius": sec.number("perception_radius_m", DEFAULT_PERCEPTION_M,
                                        minimum=0.0, exclusive_minimum=True),
        "separation_range": sec.number("separation_range_m", DEFAULT_RANGE_M,
                                       minimum=0.0, exclusive_minimum=True),
        "avoidance_range": sec.number("avoidance_range_m", DEFAULT_RANGE_M,
                                      minimum=0.0, exclusive_minimum=True),
        "ideal_neighbours": sec.number("ideal_neighbours", 6.0, minimum=0.0,
                                       exclusive_minimum=True),
        "max_speed": sec.number("max_speed_m_s", DEFAULT_MAX_SPEED_M_S, minimum=0.0,
                                exclusive_minimum=True),
    }
    smallest = min(values["separation_range"], values["avoidance_range"])
    values["d_min"] = sec.number("d_min_m", DEFAULT_D_MIN_RATIO * smallest, minimum=0.0,
                                 exclusive_minimum=True)
    for key in ("min_speed_m_s", "min_speed_reset_m_s", "separation_factor", "avoidance_factor"):
        values[_FLOCK_KEYS[key]] = sec.optional_number(key, minimum=0.0)
    values["conventional_repulsion"] = sec.choice("conventional_repulsion", ("unit", "raw"),
                                                  "unit")
    weights = sec.section("fixed_weights")
    if weights is not None:
        w = {f.name: weights.number(f.name, f.default, minimum=0.0) for f in fields(FixedWeights)}
        weights.finish()
        values["fixed_weights"] = FixedWeights(**w)
    try:
        params = FlockParams(**values)
    except ParamsError as err:
        # FlockParams names its own field ("d_min: ..."); map it back to the mission key.
        message = str(err)
        name, _, reason = message.partition(": ")
        mission_key = next((k for k, f in _FLOCK_KEYS.items() if f == name), None)
        if mission_key is None:
            fail(sec.path, message, sec.source)
        sec.fail(mission_key, reason.replace(name, mission_key))
    spacing = sec.number("obstacle_spacing_m", 1.0, minimum=0.05, maximum=100.0)
    if spacing > params.avoidance_range / 2:
        sec.fail("obstacle_spacing_m", f"must be at most half of avoidance_range_m "
                 f"({params.avoidance_range / 2:g}) or obstacles can slip between samples")
    spec = FlockingSpec(
        scheme=cast(Any, scheme),
        params=params,
        obstacle_spacing_m=spacing,
        sensed_obstacles=sec.boolean("sensed_obstacles", True),
        altitude_gain_1_s=sec.number("altitude_gain_1_s", 1.0, minimum=0.0, maximum=10.0),
        max_climb_m_s=sec.number("max_climb_m_s", 1.5, minimum=0.0, exclusive_minimum=True,
                                 maximum=20.0),
    )
    sec.finish()
    return spec


# --- failsafe, fence, phases ------------------------------------------------------------------


def _failsafe(sec: Section | None) -> FailsafeSpec:
    if sec is None:
        return FailsafeSpec()
    d = FailsafeSpec()
    stale = sec.number("stale_after_s", d.stale_after_s, minimum=0.0, exclusive_minimum=True)
    lost = sec.number("lost_after_s", d.lost_after_s, minimum=0.0, exclusive_minimum=True)
    if lost < stale:
        sec.fail("lost_after_s", f"must be at least stale_after_s ({stale:g}), got {lost:g}")
    spec = FailsafeSpec(
        stale_after_s=stale,
        stale_action=cast(Any, sec.choice("stale_action", FENCE_ACTIONS, d.stale_action)),
        lost_after_s=lost,
        abort_on_vehicle_failure=sec.boolean("abort_on_vehicle_failure",
                                             d.abort_on_vehicle_failure),
        min_separation_m=sec.number("min_separation_m", d.min_separation_m, minimum=0.0),
        min_vehicles=sec.integer("min_vehicles", d.min_vehicles, minimum=0),
    )
    sec.finish()
    return spec


def _geofence(sec: Section | None, origin: GeoPoint) -> GeofenceSpec | None:
    if sec is None:
        return None
    polygon: tuple[tuple[float, float], ...] | None = None
    if sec.has("polygon"):
        points = sec.sequence("polygon")
        if len(points) < 3:
            sec.fail("polygon", f"needs at least 3 vertices, got {len(points)}")
        polygon = tuple(
            _position_ne(p, f"{sec.field('polygon')}[{i}]", sec.source, origin)
            for i, p in enumerate(points)
        )
        if not _is_simple(polygon):
            sec.fail("polygon", "edges cross each other; list vertices in order around the fence")
        if abs(_signed_area(polygon)) < 1e-6:
            sec.fail("polygon", "has zero area")
    ceiling = sec.optional_number("ceiling_m", minimum=0.0, exclusive_minimum=True)
    floor = sec.optional_number("floor_m", minimum=0.0)
    if ceiling is not None and floor is not None and floor >= ceiling:
        sec.fail("floor_m", f"must be below ceiling_m ({ceiling:g}), got {floor:g}")
    action = sec.choice("action", FENCE_ACTIONS, "hold")
    sec.finish()
    if polygon is None and ceiling is None and floor is None:
        sec.fail("polygon", "a geofence needs a polygon, a ceiling_m or a floor_m")
    return GeofenceSpec(polygon, ceiling, floor, cast(Any, action))


def _signed_area(poly: Sequence[tuple[float, float]]) -> float:
    xs = np.array([p[0] for p in poly])
    ys = np.array([p[1] for p in poly])
    return 0.5 * float(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1)))


def _is_simple(poly: Sequence[tuple[float, float]]) -> bool:
    """No two non-adjacent edges intersect (O(V^2); fences have few vertices)."""

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    n = len(poly)
    edges = [(poly[i], poly[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            (a, b), (c, d) = edges[i], edges[j]
            d1, d2 = cross(c, d, a), cross(c, d, b)
            d3, d4 = cross(a, b, c), cross(a, b, d)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return False
    return True


def _phases(sec: Section | None) -> PhasesSpec:
    d = PhasesSpec()
    if sec is None:
        return d
    limits: dict[str, PhaseLimit] = {}
    for phase in PHASES:
        default = d.get(phase)
        sub = sec.section(phase)
        if sub is None:
            limits[phase] = default
            continue
        limits[phase] = PhaseLimit(
            timeout_s=sub.number("timeout_s", default.timeout_s, minimum=0.0,
                                 exclusive_minimum=True),
            retries=sub.integer("retries", default.retries, minimum=0, maximum=20),
        )
        sub.finish()
    sec.finish()
    return PhasesSpec(**limits)


def _ground_station(sec: Section | None) -> GroundStationSpec:
    if sec is None:
        return GroundStationSpec()
    d = GroundStationSpec()
    spec = GroundStationSpec(
        system_id=sec.integer("system_id", d.system_id, minimum=1, maximum=255),
        component_id=sec.integer("component_id", d.component_id, minimum=1, maximum=255),
    )
    sec.finish()
    return spec


# --- mqtt, log ---------------------------------------------------------------------------------


def _mqtt(sec: Section | None, mission_name: str, control_rate_hz: float) -> MqttSpec | None:
    if sec is None:
        return None
    d = MqttSpec()
    prefix = sec.string("topic_prefix", f"swarmctl/{_topic_safe(mission_name)}")
    if any(c in prefix for c in "+#\0") or prefix.startswith("/") or prefix.endswith("/"):
        sec.fail("topic_prefix", f"must not contain '+', '#' or start/end with '/', got {prefix!r}")
    rate = sec.number("rate_hz", d.rate_hz, minimum=0.0, exclusive_minimum=True)
    if rate > control_rate_hz:
        sec.fail("rate_hz", f"must not exceed control_rate_hz ({control_rate_hz:g}), got {rate:g}")
    spec = MqttSpec(
        host=sec.string("host", d.host),
        port=sec.integer("port", d.port, minimum=1, maximum=65535),
        topic_prefix=prefix,
        client_id=sec.string("client_id", "", non_empty=False),
        rate_hz=rate,
        commands=sec.boolean("commands", d.commands),
        qos=sec.integer("qos", d.qos, minimum=0, maximum=2),
    )
    sec.finish()
    return spec


def _topic_safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "mission"


def _log(sec: Section | None) -> LogSpec:
    if sec is None:
        return LogSpec()
    d = LogSpec()
    spec = LogSpec(
        directory=Path(sec.string("directory", str(d.directory))),
        tlog=sec.boolean("tlog", d.tlog),
        trace=sec.boolean("trace", d.trace),
        summary=sec.boolean("summary", d.summary),
    )
    sec.finish()
    return spec


# --- sitl ----------------------------------------------------------------------------------------


# The SITL's fault kinds and their numeric options (sitl_sim/config.py, docs/sitl.md),
# repeated here because swarmctl never imports sitl_sim and `check` should catch typos.
SITL_FAULT_KINDS: tuple[str, ...] = ("link", "gps_noise", "link_silent", "motor_failure")
SITL_FAULT_OPTIONS: tuple[str, ...] = ("loss_fraction", "latency_ms", "jitter_ms", "std_m")
# Settings `options` may pass to the SITL as-is; anything else is a typo.
SITL_OPTIONS: tuple[str, ...] = (
    "sim_rate_hz", "position_rate_hz", "collision_distance_m", "range_sensor_max_m",
    "range_sensor_rate_hz", "time_constant_s", "max_accel_m_s2", "max_speed_m_s",
    "wind_gust_std_m_s", "failsafe", "ports",
)


def _sitl(
    sec: Section | None,
    vehicles: Sequence[VehicleSpec],
    mission_obstacles: tuple[Shape, ...],
    src: str | None,
) -> SitlSpec | None:
    if sec is None:
        return None
    ids = [v.id for v in vehicles]
    speedup = sec.number("speedup", 1.0, minimum=0.0, exclusive_minimum=True, maximum=1000.0)
    wind = (
        _vector3(sec, "wind_ned_m_s", limit=30.0) if sec.has("wind_ned_m_s") else (0.0, 0.0, 0.0)
    )
    seed = sec.integer("seed", 0, minimum=0, maximum=2**31 - 1)
    obstacles = (
        _obstacles(sec.raw("obstacles"), sec.field("obstacles"), src)
        if sec.has("obstacles")
        else mission_obstacles
    )
    starts, offsets = _sitl_vehicles(sec, ids)
    faults = tuple(
        _sitl_fault(Section(entry, f"{sec.field('faults')}[{i}]", src), ids)
        for i, entry in enumerate(sec.sequence("faults", []))
    )
    opts = sec.section("options")
    options: tuple[tuple[str, Any], ...] = ()
    if opts is not None:
        opts.finish(SITL_OPTIONS)
        options = tuple(opts.data.items())
    sec.finish()
    return SitlSpec(
        vehicles=tuple(
            SitlVehicle(vid, starts[vid], offsets.get(vid, (0.0, 0.0, 0.0))) for vid in ids
        ),
        speedup=speedup,
        wind_ned_m_s=wind,
        obstacles=obstacles,
        faults=faults,
        seed=seed,
        options=options,
    )


def _vector3(sec: Section, key: str, *, limit: float) -> tuple[float, float, float]:
    seq = sec.sequence(key)
    if len(seq) != 3:
        sec.fail(key, f"expected [north, east, down], got {len(seq)} values")
    f = sec.field(key)
    n, e, d = (check_number(x, f"{f}[{i}]", sec.source, minimum=-limit, maximum=limit)
               for i, x in enumerate(seq))
    return n, e, d


def _sitl_vehicles(
    sec: Section, ids: Sequence[str]
) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[float, float, float]]]:
    """Start positions (explicit, else a layout about center_ne_m) and EKF origin offsets."""
    src = sec.source
    layout = sec.section("layout")
    spacing_m, center, kind = 4.0, (0.0, 0.0), "grid"
    if layout is not None:
        kind = layout.choice("type", ("grid", "line", "circle"), "grid")
        spacing_m = layout.number("spacing_m", spacing_m, minimum=0.5, maximum=1000.0)
        if layout.has("center_ne_m"):
            center = _pair(layout.raw("center_ne_m"), layout.field("center_ne_m"), src)
        layout.finish()
    starts: dict[str, tuple[float, float]] = {}
    offsets: dict[str, tuple[float, float, float]] = {}
    per_vehicle = sec.section("vehicles")
    if per_vehicle is not None:
        for vid in per_vehicle.data:
            if vid not in ids:
                _unknown_vehicle(per_vehicle.field(vid), vid, ids, src)
            one = per_vehicle.section(vid, required=True)
            assert one is not None
            if one.has("start_ne_m"):
                starts[vid] = _pair(one.raw("start_ne_m"), one.field("start_ne_m"), src)
            if one.has("origin_offset_ned_m"):
                offsets[vid] = _vector3(one, "origin_offset_ned_m", limit=100_000.0)
            one.finish()
        per_vehicle.finish()
    unplaced = [vid for vid in ids if vid not in starts]
    for vid, ne in zip(unplaced, _layout(kind, len(unplaced), spacing_m, center), strict=True):
        starts[vid] = ne
    return starts, offsets


def _layout(kind: str, count: int, spacing_m: float,
            center: tuple[float, float]) -> list[tuple[float, float]]:
    """``count`` ground positions ``spacing_m`` apart, centred on ``center``."""
    if count == 0:
        return []
    if kind == "circle":
        radius = spacing_m / (2.0 * math.sin(math.pi / count)) if count > 1 else 0.0
        return [(center[0] + radius * math.cos(2 * math.pi * k / count),
                 center[1] + radius * math.sin(2 * math.pi * k / count)) for k in range(count)]
    cols = max(1, math.ceil(math.sqrt(count))) if kind == "grid" else count
    rows = math.ceil(count / cols)
    return [(center[0] + (k // cols - (rows - 1) / 2) * spacing_m,
             center[1] + (k % cols - (cols - 1) / 2) * spacing_m) for k in range(count)]


def _sitl_fault(fsec: Section, ids: Sequence[str]) -> SitlFault:
    vid = fsec.string("vehicle")
    if vid not in ids:
        _unknown_vehicle(fsec.field("vehicle"), vid, ids, fsec.source)
    kind = fsec.choice("type", SITL_FAULT_KINDS)
    at_s = fsec.number("at_s", 0.0, minimum=0.0)
    options = tuple(
        (name, fsec.number(name, minimum=0.0)) for name in SITL_FAULT_OPTIONS if fsec.has(name)
    )
    if dict(options).get("loss_fraction", 0.0) > 1.0:
        fsec.fail("loss_fraction", "must be in [0, 1]")
    fsec.finish()
    return SitlFault(vid, kind, at_s, options)


def _unknown_vehicle(field: str, vid: str, ids: Sequence[str], src: str | None) -> None:
    fail(field, f"no vehicle with id {vid!r}{suggestion(vid, ids)}", src)


# --- cross-section checks ------------------------------------------------------------------------


def _cross_check(m: Mission, entry_of: Sequence[int], src: str | None) -> None:
    gcs = m.ground_station.system_id
    # The link layer signs and verifies with one key for the whole swarm (and rejects
    # unsigned packets once it has a key): a mixed swarm could not fly.
    first = m.vehicles[0]
    for i, v in enumerate(m.vehicles):
        if v.signing_key != first.signing_key:
            key = ("signing_key_env" if (v.signing_key_source or "").startswith("env:")
                   else "signing_key_file")
            fail(f"vehicles[{entry_of[i]}].{key}",
                 f"{v.id!r} has {_key_text(v)} but {first.id!r} has {_key_text(first)}; "
                 "every vehicle must use the same signing key (or none)", src)
    for i, v in enumerate(m.vehicles):
        if v.system_id == gcs:
            fail(f"vehicles[{entry_of[i]}].system_id",
                 f"system id {gcs} is the ground station's (ground_station.system_id)", src)
    for k, wp in enumerate(m.waypoints):
        for j, shape in enumerate(m.obstacles):
            if float(shape.distance(np.array([wp.north_m, wp.east_m]))) <= 0.0:
                fail(f"waypoints[{k}]", f"lies inside obstacles[{j}]", src)
    if m.sitl is not None:
        _check_sitl_starts(m, src)
    fence = m.geofence
    if fence is None:
        return
    for i, v in enumerate(m.vehicles):
        path = f"vehicles[{entry_of[i]}].altitude_m"
        if v.altitude_m == m.altitude_m:
            path = "altitude_m"
        if fence.ceiling_m is not None and v.altitude_m > fence.ceiling_m:
            fail(path, f"{v.id}: altitude {v.altitude_m:g} m is above geofence.ceiling_m "
                 f"({fence.ceiling_m:g} m)", src)
        if fence.floor_m is not None and v.altitude_m < fence.floor_m:
            fail(path, f"{v.id}: altitude {v.altitude_m:g} m is below geofence.floor_m "
                 f"({fence.floor_m:g} m)", src)
    if fence.polygon_ne_m is None:
        return
    inside = Polygon(np.array(fence.polygon_ne_m, dtype=np.float64))
    for k, wp in enumerate(m.waypoints):
        if float(inside.distance(np.array([wp.north_m, wp.east_m]))) > 0.0:
            fail(f"waypoints[{k}]", f"({wp.north_m:.1f} N, {wp.east_m:.1f} E) is outside the "
                 "geofence polygon", src)
    if m.sitl is not None:
        for sv in m.sitl.vehicles:
            if float(inside.distance(np.array(sv.start_ne_m))) > 0.0:
                fail(f"sitl.vehicles.{sv.vehicle_id}.start_ne_m",
                     f"start ({sv.start_ne_m[0]:.1f} N, {sv.start_ne_m[1]:.1f} E) is outside "
                     "the geofence polygon", src)


def _key_text(v: VehicleSpec) -> str:
    if v.signing_key is None:
        return "no signing key"
    return f"the key from {v.signing_key_source}"


def _check_sitl_starts(m: Mission, src: str | None) -> None:
    assert m.sitl is not None
    starts = np.array([sv.start_ne_m for sv in m.sitl.vehicles], dtype=np.float64)
    for idx, sv in enumerate(m.sitl.vehicles):
        for j, shape in enumerate(m.sitl.obstacles):
            if float(shape.distance(starts[idx])) <= 0.0:
                fail(f"sitl.vehicles.{sv.vehicle_id}.start_ne_m",
                     f"start lies inside obstacles[{j}]", src)
    if len(starts) > 1:
        gaps = np.linalg.norm(starts[:, None, :] - starts[None, :, :], axis=-1)
        np.fill_diagonal(gaps, np.inf)
        a, b = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
        limit = max(m.failsafe.min_separation_m, 0.5)
        if gaps[a, b] < limit:
            ida, idb = m.sitl.vehicles[a].vehicle_id, m.sitl.vehicles[b].vehicle_id
            fail(f"sitl.vehicles.{idb}.start_ne_m",
                 f"starts {gaps[a, b]:.2f} m from {ida!r}, closer than {limit:g} m", src)

