"""Checks across sections, run once every section has parsed: one signing key for the
swarm, no vehicle with the ground station's system id, waypoints outside obstacles
and inside the geofence, altitudes between the fence's floor and ceiling, SITL
start positions apart, outside obstacles and inside the fence.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from swarmctl.mission.schema import Mission, VehicleSpec
from swarmctl.obstacles import Polygon
from swarmctl.schema import fail

__all__ = ["cross_check"]


def cross_check(m: Mission, entry_of: Sequence[int], src: str | None) -> None:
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
