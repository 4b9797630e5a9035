"""Field readers shared by the mission's sections: geodetic points, north/east pairs,
NED vectors, obstacle lists and vehicle-id references. Each raises a one-line
:class:`~swarmctl.errors.MissionError` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from swarmctl.errors import MissionError
from swarmctl.frames import GeoPoint, ned_from_geodetic
from swarmctl.obstacles import Shape, parse_obstacle
from swarmctl.schema import (
    MAX_DISTANCE_M,
    MISSING,
    Section,
    check_number,
    check_sequence,
    describe,
    fail,
    show,
    suggestion,
)

__all__ = ["geo_point", "obstacles_field", "pair", "position_from_section", "position_ne",
           "unknown_vehicle", "vector3"]


def geo_point(sec: Section | None, *, require_alt: bool) -> GeoPoint:
    assert sec is not None
    lat = sec.number("lat_deg", minimum=-90.0, maximum=90.0)
    lon = sec.number("lon_deg", minimum=-180.0, maximum=180.0)
    alt = sec.number("alt_m", MISSING if require_alt else 0.0, minimum=-500.0, maximum=10000.0)
    sec.finish()
    return GeoPoint(lat, lon, alt)


def position_ne(value: Any, field: str, src: str | None, origin: GeoPoint) -> tuple[float, float]:
    """[north, east], {north_m, east_m} or {lat_deg, lon_deg} -> (north_m, east_m)."""
    if isinstance(value, Mapping):
        sec = Section(value, field, src)
        ne = position_from_section(sec, origin)
        sec.finish()
        return ne
    return pair(value, field, src)


def position_from_section(sec: Section, origin: GeoPoint) -> tuple[float, float]:
    by_ne = "north_m" in sec.data or "east_m" in sec.data
    by_geo = "lat_deg" in sec.data or "lon_deg" in sec.data
    if by_ne and by_geo:
        sec.fail("lat_deg", "give either north_m/east_m or lat_deg/lon_deg, not both")
    if by_geo:
        lat = sec.number("lat_deg", minimum=-90.0, maximum=90.0)
        lon = sec.number("lon_deg", minimum=-180.0, maximum=180.0)
        ned = ned_from_geodetic(lat, lon, origin.alt_m, origin)
        north, east = float(ned[0]), float(ned[1])
        if max(abs(north), abs(east)) > MAX_DISTANCE_M:
            sec.fail("lat_deg", f"({lat:g}, {lon:g}) is {max(abs(north), abs(east)) / 1000:.0f} km "
                     f"from the origin; positions must be within {MAX_DISTANCE_M / 1000:g} km")
        return north, east
    return (sec.number("north_m", minimum=-MAX_DISTANCE_M, maximum=MAX_DISTANCE_M),
            sec.number("east_m", minimum=-MAX_DISTANCE_M, maximum=MAX_DISTANCE_M))


def pair(value: Any, field: str, src: str | None) -> tuple[float, float]:
    seq = check_sequence(value, field, src)
    if len(seq) != 2:
        fail(field, f"expected [north_m, east_m], got a list of {len(seq)}", src)
    return (
        check_number(seq[0], f"{field}[0]", src, minimum=-MAX_DISTANCE_M, maximum=MAX_DISTANCE_M),
        check_number(seq[1], f"{field}[1]", src, minimum=-MAX_DISTANCE_M, maximum=MAX_DISTANCE_M),
    )


def vector3(sec: Section, key: str, *, limit: float) -> tuple[float, float, float]:
    seq = sec.sequence(key)
    if len(seq) != 3:
        sec.fail(key, f"expected [north, east, down], got {len(seq)} values")
    f = sec.field(key)
    n, e, d = (check_number(x, f"{f}[{i}]", sec.source, minimum=-limit, maximum=limit)
               for i, x in enumerate(seq))
    return n, e, d


def obstacles_field(specs: Any, field: str, src: str | None) -> tuple[Shape, ...]:
    """The shapes of an obstacle list, parsed by swarmctl.obstacles one entry at a time."""
    if specs is None:
        return ()
    if not isinstance(specs, Sequence) or isinstance(specs, str):
        fail(field, f"expected a list of obstacles, got {describe(specs)}", src)
    shapes: list[Shape] = []
    for i, spec in enumerate(specs):
        where = f"{field}[{i}]"
        # parse_obstacle looks the type up in a dict: an unhashable one (a list) would be
        # a TypeError, not a user's one-line error
        if isinstance(spec, Mapping) and not isinstance(spec.get("type"), str | None):
            fail(f"{where}.type", f"expected a shape name, got {describe(spec['type'])}", src)
        try:
            shapes.append(parse_obstacle(spec, where))
        except MissionError as err:
            # obstacles.py does not know the file; add it so the line names the source.
            raise MissionError(err.field, err.reason, src) from None
        except ValueError as err:
            # a shape's own checks (e.g. a box so large its corners round to zero area)
            fail(where, str(err).splitlines()[0], src)
    return tuple(shapes)


def unknown_vehicle(field: str, vid: str, ids: Sequence[str], src: str | None) -> None:
    fail(field, f"no vehicle with id {show(vid)}{suggestion(vid, ids)}", src)
