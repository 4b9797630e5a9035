"""The console's messages: ``hello`` (the map's fixed layers), ``snapshot``, ``motion``, ``event``.

Pure functions from the mission and :class:`~swarmctl.state.SwarmSnapshot` to plain
JSON-ready dicts (and the binary ``motion`` frame), as docs/console.md specifies them.
Positions are NED metres about the mission origin; the page draws ``[north_m, east_m]``
north up.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

from swarmctl.mission.schema import COMMAND_ACTIONS, Mission
from swarmctl.state import SwarmSnapshot, VehicleSnapshot
from swarmctl.telemetry.jsonsafe import dumps

__all__ = [
    "AIRBORNE_PHASES",
    "MOTION_VERSION",
    "event_message",
    "hello_message",
    "min_separation_m",
    "motion_frame",
    "read_motion_frame",
    "snapshot_head",
    "snapshot_message",
    "vehicle_entry",
    "vehicle_json",
]

# Vehicles counted for the swarm's current minimum separation: in the air under someone's command.
AIRBORNE_PHASES = frozenset({"taking_off", "entering", "flocking", "stale", "rejoining", "holding",
                             "landing", "returning"})
_MOVING_M_S = 0.2  # below this ground speed a vehicle has no heading (null)


def _pairs(points: Any) -> list[list[float]]:
    arr = np.asarray(points, dtype=float).reshape(-1, 2)
    return [[round(float(n), 2), round(float(e), 2)] for n, e in arr]


def _shape(shape: Any) -> dict[str, Any]:
    """An obstacle shape as the page draws it: a polygon or a circle (else its outline points)."""
    if hasattr(shape, "radius") and hasattr(shape, "center"):
        n, e = (float(x) for x in np.asarray(shape.center, dtype=float)[:2])
        return {"kind": "circle", "centre_ne_m": [n, e], "radius_m": float(shape.radius)}
    if hasattr(shape, "vertices"):
        return {"kind": "polygon", "points_ne_m": _pairs(shape.vertices)}
    return {"kind": "polygon", "points_ne_m": _pairs(shape.boundary_points(1.0))}


def hello_message(mission: Mission, *, token_required: bool = True,
                  tile_url: str | None = None) -> dict[str, Any]:
    """The first message of a live console: what does not change during the flight."""
    fence = mission.geofence
    geofence = None
    if fence is not None:
        geofence = {
            "polygon_ne_m": None if fence.polygon_ne_m is None else _pairs(fence.polygon_ne_m),
            "ceiling_m": fence.ceiling_m,
            "floor_m": fence.floor_m,
        }
    return {
        "type": "hello",
        "mode": "live",
        "mission": mission.name,
        "vehicle_ids": [v.id for v in mission.vehicles],
        "units": "m",
        "origin": {"lat_deg": mission.origin.lat_deg, "lon_deg": mission.origin.lon_deg},
        "obstacles": [_shape(s) for s in mission.obstacles],
        "obstacle_points_ne_m": [],
        "geofence": geofence,
        "waypoints": [{"name": w.name, "north_m": w.north_m, "east_m": w.east_m,
                       "arrival_radius_m": w.arrival_radius_m} for w in mission.waypoints],
        "tile_url": tile_url,
        "commands": {"actions": list(COMMAND_ACTIONS), "token_required": token_required},
        "replay": None,
    }


def _heading_deg(v: VehicleSnapshot) -> float | None:
    vn, ve, _ = v.velocity_ned_m_s
    if math.hypot(vn, ve) < _MOVING_M_S:
        return None
    return round(math.degrees(math.atan2(ve, vn)) % 360.0, 1)


def vehicle_entry(v: VehicleSnapshot) -> dict[str, Any]:
    """One vehicle of a snapshot message."""
    n, e, d = v.position_ned_m
    return {
        "vehicle_id": v.vehicle_id,
        "system_id": v.system_id,
        "phase": v.phase,
        "mode": v.mode,
        "armed": v.armed,
        "position_ned_m": [round(n, 3), round(e, 3), round(d, 3)],
        "velocity_ned_m_s": [round(x, 3) for x in v.velocity_ned_m_s],
        "speed_m_s": round(v.speed_m_s, 3),
        "altitude_m": round(-d, 3),
        "heading_deg": _heading_deg(v),
        "link_quality": round(v.link_quality, 3),
        "telemetry_age_s": None if v.telemetry_age_s is None else round(v.telemetry_age_s, 4),
        "rtt_s": None if v.rtt_s is None else round(v.rtt_s, 4),
        "heartbeat_age_s": round(v.heartbeat_age_s, 3),
        "guard_interventions": v.guard_interventions,
        "neighbour_count": v.neighbour_count,
        "rejected": v.rejected,
        "stale": v.stale,
        "lost": v.lost,
        "crashed": v.crashed,
        "arrived": v.arrived,
    }


_JSON_STRINGS: dict[str, str] = {}  # ids, phases and modes repeat every snapshot
_BOOL = {True: "true", False: "false"}
_VEHICLE_FORMAT = (
    '{"vehicle_id":%s,"system_id":%d,"phase":%s,"mode":%s,"armed":%s,'
    '"position_ned_m":[%.3f,%.3f,%.3f],"velocity_ned_m_s":[%.3f,%.3f,%.3f],'
    '"speed_m_s":%.3f,"altitude_m":%.3f,"heading_deg":%s,"link_quality":%.3f,'
    '"telemetry_age_s":%s,"rtt_s":%s,"heartbeat_age_s":%.3f,"guard_interventions":%d,'
    '"neighbour_count":%d,"rejected":%d,"stale":%s,"lost":%s,"crashed":%s,"arrived":%s}'
)


def _json_string(text: str) -> str:
    out = _JSON_STRINGS.get(text)
    if out is None:
        out = json.dumps(text)
        if len(_JSON_STRINGS) < 4096:
            _JSON_STRINGS[text] = out
    return out


def vehicle_json(v: VehicleSnapshot) -> str:
    """``vehicle_entry(v)`` as JSON text, formatted directly (no dict, no encoder): a
    250-vehicle snapshot in about a third of the time and with a fraction of the
    allocations. Parsed, it equals ``jsonsafe.dumps(vehicle_entry(v))`` (tests check it);
    a non-finite number takes that path (it becomes null)."""
    n, e, d = v.position_ned_m
    vn, ve, vd = v.velocity_ned_m_s
    age, rtt, quality, heartbeat = v.telemetry_age_s, v.rtt_s, v.link_quality, v.heartbeat_age_s
    finite = math.isfinite
    if not (finite(n) and finite(e) and finite(d) and finite(vn) and finite(ve) and finite(vd)
            and finite(quality) and finite(heartbeat)
            and (age is None or finite(age)) and (rtt is None or finite(rtt))):
        return dumps(vehicle_entry(v))
    heading = _heading_deg(v)
    return _VEHICLE_FORMAT % (
        _json_string(v.vehicle_id), v.system_id, _json_string(v.phase), _json_string(v.mode),
        _BOOL[bool(v.armed)], n, e, d, vn, ve, vd, v.speed_m_s, -d,
        "null" if heading is None else repr(heading), quality,
        "null" if age is None else f"{age:.4f}", "null" if rtt is None else f"{rtt:.4f}",
        heartbeat, v.guard_interventions, v.neighbour_count, v.rejected,
        _BOOL[bool(v.stale)], _BOOL[bool(v.lost)], _BOOL[bool(v.crashed)], _BOOL[bool(v.arrived)])


def min_separation_m(vehicles: Sequence[VehicleSnapshot]) -> float | None:
    """The closest pair (3-D) among the airborne vehicles now; None with fewer than two."""
    pts = np.array([v.position_ned_m for v in vehicles if v.phase in AIRBORNE_PHASES], dtype=float)
    if len(pts) < 2:
        return None
    from scipy.spatial.distance import pdist

    return round(float(pdist(pts).min()), 3)


def snapshot_message(
    snap: SwarmSnapshot,
    *,
    target_ne_m: Sequence[float] | None = None,
    sensed_points_ne_m: Any = None,
) -> dict[str, Any]:
    """One snapshot as the page reads it; built off the control path (the push task)."""
    msg = snapshot_head(snap, target_ne_m=target_ne_m, sensed_points_ne_m=sensed_points_ne_m)
    msg["vehicles"] = [vehicle_entry(v) for v in snap.vehicles]
    return msg


def snapshot_head(
    snap: SwarmSnapshot,
    *,
    target_ne_m: Sequence[float] | None = None,
    sensed_points_ne_m: Any = None,
) -> dict[str, Any]:
    """The snapshot message without its ``vehicles`` (which the push task adds in pieces)."""
    target = None
    if target_ne_m is not None and all(math.isfinite(float(x)) for x in target_ne_m[:2]):
        target = [round(float(target_ne_m[0]), 2), round(float(target_ne_m[1]), 2)]
    sensed = [] if sensed_points_ne_m is None or len(sensed_points_ne_m) == 0 else _pairs(sensed_points_ne_m)
    return {
        "type": "snapshot",
        "time_s": snap.time_s,
        "elapsed_s": snap.elapsed_s,
        "compactness_m": round(snap.compactness_m, 3),
        "min_separation_m": min_separation_m(snap.vehicles),
        "waypoint_index": snap.waypoint_index,
        "waypoint_count": snap.waypoint_count,
        "phase": snap.phase,
        "bad_packets": snap.bad_packets,
        "target_ne_m": target,
        "sensed_points_ne_m": sensed,
    }


def event_message(time_s: float, text: str, level: str = "info") -> dict[str, Any]:
    return {"type": "event", "time_s": round(time_s, 3), "level": level, "text": text}


# A motion frame: a binary WebSocket message, little-endian. A 16-byte head (float64
# time_s, uint32 vehicle count, uint32 MOTION_VERSION), then per vehicle in the order of
# hello.vehicle_ids six float32: north, east, down (m), v_north, v_east, v_down (m/s).
# NaN where a value is not known. docs/console.md, "motion".
MOTION_VERSION = 1
_MOTION_HEAD = struct.Struct("<dII")


def motion_frame(time_s: float, position_ned_m: Any, velocity_ned_m_s: Any) -> bytes:
    """The frames between snapshots (about 6 kB and a few microseconds at 250 vehicles)."""
    p = np.asarray(position_ned_m, dtype=float)
    v = np.asarray(velocity_ned_m_s, dtype=float)
    if p.ndim != 2 or p.shape[1] < 3 or v.shape != p.shape:
        raise ValueError(f"positions {p.shape} and velocities {v.shape}: expected two (N, 3) arrays")
    body = np.empty((len(p), 6), dtype="<f4")
    body[:, :3] = p[:, :3]
    body[:, 3:] = v[:, :3]
    return _MOTION_HEAD.pack(float(time_s), len(p), MOTION_VERSION) + body.tobytes()


def read_motion_frame(data: bytes) -> tuple[float, Any, Any]:
    """(time_s, positions (N, 3), velocities (N, 3)) of a motion frame; ValueError if it is not one."""
    if len(data) < _MOTION_HEAD.size:
        raise ValueError(f"motion frame of {len(data)} bytes: shorter than its head")
    time_s, n, version = _MOTION_HEAD.unpack_from(data)
    if version != MOTION_VERSION or len(data) != _MOTION_HEAD.size + 24 * n:
        raise ValueError(f"not a version {MOTION_VERSION} motion frame of {n} vehicles "
                         f"({len(data)} bytes, version {version})")
    body = np.frombuffer(data, dtype="<f4", offset=_MOTION_HEAD.size).reshape(n, 6)
    return time_s, body[:, :3].astype(float), body[:, 3:].astype(float)
