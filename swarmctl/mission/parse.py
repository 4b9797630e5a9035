"""Mission validation: a parsed YAML document (plain dicts and lists) -> :class:`Mission`.

This module owns the top level and the small sections (waypoints, flocking,
failsafe, geofence, phases, log); the vehicles, mqtt, sitl and cross-section
rules live in ``vehicles``, ``mqtt``, ``sitl`` and ``checks`` beside it. The first
mistake found raises one :class:`~swarmctl.errors.MissionError` naming the field path
and the reason; nothing is returned half-built.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, cast

import numpy as np

from swarmctl.errors import ParamsError
from swarmctl.flocking.params import FixedWeights, FlockParams
from swarmctl.frames import GeoPoint
from swarmctl.mission._positions import geo_point, obstacles_field, pair, position_from_section, position_ne
from swarmctl.mission.checks import cross_check
from swarmctl.mission.mqtt import parse_mqtt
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
    LogSpec,
    Mission,
    PhaseLimit,
    PhasesSpec,
    Waypoint,
)
from swarmctl.mission.signing import check_signing, parse_signing
from swarmctl.mission.sitl import parse_sitl
from swarmctl.mission.vehicles import parse_link_url, parse_vehicles
from swarmctl.schema import (
    MAX_COUNT,
    MAX_SPEED_M_S,
    MAX_TIME_S,
    Section,
    fail,
)

__all__ = ["parse_link_url", "parse_mission"]

# Real-quadcopter defaults (metres, m/s): see docs/mission-format.md.
DEFAULT_PERCEPTION_M = 12.0
DEFAULT_RANGE_M = 8.0
DEFAULT_D_MIN_RATIO = 0.4
DEFAULT_MAX_SPEED_M_S = 3.0
# Upper bounds (docs/mission-format.md): beyond them a value is a typo, not a flight.
MAX_RANGE_M = 10_000.0          # perception/separation/avoidance ranges, arrival radii
MAX_GAIN = 1000.0               # weights, transformation factors (1/m)
MAX_FAILSAFE_S = 3600.0         # stale / lost telemetry
MAX_SEPARATION_M = 1000.0
MAX_CEILING_M = 10_000.0        # geofence ceiling and floor above the origin

TOP_LEVEL_KEYS = (
    "name", "description", "origin", "altitude_m", "autopilot", "arrival_radius_m",
    "control_rate_hz", "vehicles", "waypoints", "obstacles", "flocking", "failsafe",
    "geofence", "end", "phases", "ground_station", "mqtt", "log", "sitl", "signing",
)


def parse_mission(data: Any, source: str | Path | None = None) -> Mission:
    """Validate a parsed mission document; raise MissionError on the first mistake."""
    src = None if source is None else str(source)
    base_dir = Path(source).parent if source is not None else Path.cwd()
    top = Section(data, "", src)
    if "origin" not in top.data and {"world", "swarm"} & set(top.data):
        fail("file", "this is an experiment file (world/swarm sections), not a flight mission; "
             "run it with `swarmctl experiment` (docs/experiments.md)", src)

    top.only(TOP_LEVEL_KEYS)
    default_name = Path(source).stem if source is not None else "mission"
    name = top.string("name", default_name)
    if top.has("description"):
        top.string("description", non_empty=False)
    origin = geo_point(top.section("origin", required=True), require_alt=True)
    altitude_m = top.number("altitude_m", 10.0, minimum=0.0, exclusive_minimum=True)
    if altitude_m > 1000.0:
        top.fail("altitude_m", f"must be at most 1000, got {altitude_m:g}")
    default_autopilot = top.choice("autopilot", AUTOPILOTS, "px4")
    default_radius_m = top.number("arrival_radius_m", 5.0, minimum=0.0, exclusive_minimum=True,
                                  maximum=MAX_RANGE_M)
    control_rate_hz = top.number("control_rate_hz", 20.0, minimum=2.0, exclusive_minimum=True)
    if control_rate_hz > 100.0:
        top.fail("control_rate_hz", f"must be at most 100, got {control_rate_hz:g}")

    ground_station = _ground_station(top.section("ground_station"))
    vehicles, entry_of = parse_vehicles(
        top.sequence("vehicles"), src, base_dir, default_autopilot, altitude_m
    )
    waypoints = _waypoints(top.sequence("waypoints"), src, origin, default_radius_m)
    obstacles = obstacles_field(top.raw("obstacles", None), "obstacles", src)
    flocking = _flocking(top.section("flocking"))
    failsafe = _failsafe(top.section("failsafe"))
    geofence = _geofence(top.section("geofence"), origin)
    end = top.choice("end", END_ACTIONS, "land")
    phases = _phases(top.section("phases"))
    mqtt = parse_mqtt(top.section("mqtt"), name, control_rate_hz, base_dir)
    log = _log(top.section("log"))
    sitl = parse_sitl(top.section("sitl"), vehicles, obstacles, src)
    signing = parse_signing(top)
    top.finish()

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
        signing=signing,
    )
    cross_check(mission, entry_of, src)
    check_signing(mission, entry_of, src)
    return mission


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
            north, east = pair(entry, path, src)
            out.append(Waypoint(north, east, default_radius_m))
            continue
        sec = Section(entry, path, src)
        sec.only(("north_m", "east_m", "lat_deg", "lon_deg", "arrival_radius_m", "name"))
        north, east = position_from_section(sec, origin)
        radius = sec.number("arrival_radius_m", default_radius_m, minimum=0.0,
                            exclusive_minimum=True, maximum=MAX_RANGE_M)
        name = sec.string("name", f"wp{index}")
        sec.finish()
        out.append(Waypoint(north, east, radius, name))
    return tuple(out)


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
    def length(key: str, default: float) -> float:
        return sec.number(key, default, minimum=0.0, exclusive_minimum=True, maximum=MAX_RANGE_M)

    values: dict[str, Any] = {
        "perception_radius": length("perception_radius_m", DEFAULT_PERCEPTION_M),
        "separation_range": length("separation_range_m", DEFAULT_RANGE_M),
        "avoidance_range": length("avoidance_range_m", DEFAULT_RANGE_M),
        "ideal_neighbours": sec.number("ideal_neighbours", 6.0, minimum=0.0,
                                       exclusive_minimum=True, maximum=MAX_COUNT),
        "max_speed": sec.number("max_speed_m_s", DEFAULT_MAX_SPEED_M_S, minimum=0.0,
                                exclusive_minimum=True, maximum=MAX_SPEED_M_S),
    }
    smallest = min(values["separation_range"], values["avoidance_range"])
    values["d_min"] = length("d_min_m", DEFAULT_D_MIN_RATIO * smallest)
    for key in ("min_speed_m_s", "min_speed_reset_m_s"):
        values[_FLOCK_KEYS[key]] = sec.optional_number(key, minimum=0.0, maximum=MAX_SPEED_M_S)
    for key in ("separation_factor", "avoidance_factor"):
        values[_FLOCK_KEYS[key]] = sec.optional_number(key, minimum=0.0, maximum=MAX_GAIN)
    values["conventional_repulsion"] = sec.choice("conventional_repulsion", ("unit", "raw"),
                                                  "unit")
    weights = sec.section("fixed_weights")
    if weights is not None:
        w = {f.name: weights.number(f.name, f.default, minimum=0.0, maximum=MAX_GAIN)
             for f in fields(FixedWeights)}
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
    stale = sec.number("stale_after_s", d.stale_after_s, minimum=0.0, exclusive_minimum=True,
                       maximum=MAX_FAILSAFE_S)
    lost = sec.number("lost_after_s", d.lost_after_s, minimum=0.0, exclusive_minimum=True,
                      maximum=MAX_FAILSAFE_S)
    if lost < stale:
        sec.fail("lost_after_s", f"must be at least stale_after_s ({stale:g}), got {lost:g}")
    spec = FailsafeSpec(
        stale_after_s=stale,
        stale_action=cast(Any, sec.choice("stale_action", FENCE_ACTIONS, d.stale_action)),
        lost_after_s=lost,
        abort_on_vehicle_failure=sec.boolean("abort_on_vehicle_failure",
                                             d.abort_on_vehicle_failure),
        min_separation_m=sec.number("min_separation_m", d.min_separation_m, minimum=0.0,
                                    maximum=MAX_SEPARATION_M),
        min_vehicles=sec.integer("min_vehicles", d.min_vehicles, minimum=0, maximum=MAX_COUNT),
        require_autopilot_failsafes=sec.boolean("require_autopilot_failsafes",
                                                d.require_autopilot_failsafes),
        autopilot_failsafe_max_s=sec.number("autopilot_failsafe_max_s", d.autopilot_failsafe_max_s,
                                            minimum=0.0, exclusive_minimum=True, maximum=600.0),
        guard=sec.boolean("guard", d.guard),
        max_decel_m_s2=sec.number("max_decel_m_s2", d.max_decel_m_s2, minimum=0.0,
                                  exclusive_minimum=True, maximum=50.0),
        response_s=sec.number("response_s", d.response_s, minimum=0.0, maximum=10.0),
        position_error_m=sec.number("position_error_m", d.position_error_m, minimum=0.0, maximum=100.0),
        gnss_sigmas=sec.number("gnss_sigmas", d.gnss_sigmas, minimum=0.0, maximum=10.0),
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
            position_ne(p, f"{sec.field('polygon')}[{i}]", sec.source, origin)
            for i, p in enumerate(points)
        )
        if not _is_simple(polygon):
            sec.fail("polygon", "edges cross each other; list vertices in order around the fence")
        if abs(_signed_area(polygon)) < 1e-6:
            sec.fail("polygon", "has zero area")
    ceiling = sec.optional_number("ceiling_m", minimum=0.0, exclusive_minimum=True,
                                  maximum=MAX_CEILING_M)
    floor = sec.optional_number("floor_m", minimum=0.0, maximum=MAX_CEILING_M)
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
                                 exclusive_minimum=True, maximum=MAX_TIME_S),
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
        heartbeat_hz=sec.number("heartbeat_hz", d.heartbeat_hz, minimum=1.0, maximum=50.0),
    )
    sec.finish()
    return spec


# --- log (the mqtt section: swarmctl/mission/mqtt.py) -------------------------------------------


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
