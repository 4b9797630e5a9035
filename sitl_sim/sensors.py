"""Simulated sensors: the 360-degree range sensor behind OBSTACLE_DISTANCE, and GPS noise.

Owns how the obstacle field is *seen*: 72 rays (5-degree sectors, sector 0 centred
on north, clockwise, MAV_FRAME_LOCAL_NED as in the OBSTACLE_DISTANCE spec) cast
from each vehicle against the field's exact polygon edges and circles; point
obstacles are binned by bearing into their sector. Vectorised over vehicles.
The field itself (``swarmctl.sim.world.ObstacleField``) is the world's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from swarmctl.sim.world import ObstacleField

__all__ = ["SECTORS", "SECTOR_DEG", "range_scan"]

FloatArray = NDArray[np.float64]
SECTORS = 72
SECTOR_DEG = 5.0
_BEARINGS = np.radians(np.arange(SECTORS) * SECTOR_DEG)
_DIRS = np.stack([np.cos(_BEARINGS), np.sin(_BEARINGS)], axis=-1)  # (72, 2) north, east


def range_scan(field: ObstacleField, positions_ned_m: FloatArray, max_range_m: float) -> FloatArray:
    """Distance (N, 72) to the nearest obstacle along each sector's ray; inf if none in range."""
    xy = np.asarray(positions_ned_m, dtype=np.float64)[:, :2]
    n = xy.shape[0]
    out = np.full((n, SECTORS), np.inf)
    if n == 0:
        return out
    near = field.distance(xy) <= max_range_m
    if not near.any():
        return out
    idx = np.nonzero(near)[0]
    p = xy[idx]  # (M, 2)
    best = np.full((len(idx), SECTORS), np.inf)
    if field.segments.shape[0] > 0:
        a = field.segments[:, 0, :]  # (S, 2)
        e = field.segments[:, 1, :] - a  # (S, 2)
        # Solve p + t d = a + u e for t >= 0, u in [0, 1] (2-D cross products).
        d = _DIRS[None, :, None, :]  # (1, 72, 1, 2)
        ap = a[None, None, :, :] - p[:, None, None, :]  # (M, 1, S, 2)
        denom = d[..., 0] * e[None, None, :, 1] - d[..., 1] * e[None, None, :, 0]  # (1, 72, S)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[..., 0] * e[None, None, :, 1] - ap[..., 1] * e[None, None, :, 0]) / denom
            u = (ap[..., 0] * d[..., 1] - ap[..., 1] * d[..., 0]) / denom
        hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
        best = np.minimum(best, np.where(hit, t, np.inf).min(axis=-1))
    if field.circles.shape[0] > 0:
        c = field.circles[:, :2]
        r = field.circles[:, 2]
        oc = c[None, :, :] - p[:, None, :]  # (M, C, 2)
        proj = np.einsum("kd,mcd->mkc", _DIRS, oc)  # (M, 72, C) along-ray distance of centre
        dist2 = np.einsum("mcd,mcd->mc", oc, oc)[:, None, :] - proj**2
        disc = r[None, None, :] ** 2 - dist2
        root = np.sqrt(np.maximum(disc, 0.0))
        t_in = proj - root
        # Inside a circle the wall is at the far root.
        t = np.where(t_in >= 0.0, t_in, proj + root)
        hit = (disc >= 0.0) & (t >= 0.0)
        best = np.minimum(best, np.where(hit, t, np.inf).min(axis=-1))
    if field.solid_points.shape[0] > 0:
        diff = field.solid_points[None, :, :] - p[:, None, :]  # (M, Q, 2)
        dist = np.hypot(diff[..., 0], diff[..., 1])
        bearing = np.degrees(np.arctan2(diff[..., 1], diff[..., 0])) % 360.0
        sector = np.rint(bearing / SECTOR_DEG).astype(np.int64) % SECTORS
        rows = np.repeat(np.arange(len(idx)), diff.shape[1])
        np.minimum.at(best, (rows, sector.ravel()), dist.ravel())
    best[best > max_range_m] = np.inf
    out[idx] = best
    return out
