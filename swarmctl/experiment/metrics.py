"""Episode measures and their summaries: flock compactness (eq. 13), crashes, safety and
flock-quality metrics, intervals.

This module owns the arithmetic of scoring: the per-frame mean pairwise distance
of the drones still flying, the per-frame metrics of a batch of episodes
(:class:`FrameMetrics`: near misses, swept closest approach between frames,
polarisation, connectivity, paths and times to the goal), and the summary of many
episodes (mean with a Student-t 95% confidence interval, percentiles, totals, counts
of capped episodes, paired differences). docs/experiments.md, "Metrics", defines
every figure.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, astuple, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

__all__ = [
    "METRICS",
    "CompactnessConvention",
    "EpisodeResult",
    "FrameMetrics",
    "MetricSettings",
    "MetricSummary",
    "Summary",
    "closest_approach",
    "largest_component",
    "mean_pairwise_distance",
    "paired_difference",
    "paired_differences",
    "polarisation",
    "summarize",
]

CompactnessConvention = Literal["authors", "two_or_more"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


PAIRWISE_DENSE_MAX = 128  # vehicles per episode: beyond, mean_pairwise_distance uses pdist


def mean_pairwise_distance(positions: ArrayLike, active: ArrayLike) -> NDArray[np.float64]:
    """Mean Euclidean distance over pairs of active vehicles, (..., N, D) -> (...).

    0 where fewer than two vehicles are active (the paper's convention). Above
    ``PAIRWISE_DENSE_MAX`` vehicles each episode's distances come from
    ``scipy.spatial.distance.pdist`` over its active vehicles (no (N, N, D) array: 1,000
    drones take 5 ms a frame instead of 36 ms), summed in another order (the last bits
    of the mean may differ from the dense path's).
    """
    pos = np.asarray(positions, dtype=np.float64)
    act = np.asarray(active, dtype=bool)
    n = pos.shape[-2]
    if n > PAIRWISE_DENSE_MAX:
        flat = pos.reshape(-1, n, pos.shape[-1])
        fa = np.broadcast_to(act, pos.shape[:-1]).reshape(-1, n)
        means = np.zeros(flat.shape[0])
        for row in range(flat.shape[0]):
            live = flat[row][fa[row]]
            if live.shape[0] >= 2:
                means[row] = float(pdist(live).mean())
        return means.reshape(pos.shape[:-2])
    diff = pos[..., :, None, :] - pos[..., None, :, :]
    dist = np.sqrt(np.einsum("...ijd,...ijd->...ij", diff, diff))
    upper = np.triu(np.ones((n, n), dtype=bool), k=1)
    pair = act[..., :, None] & act[..., None, :] & upper
    count = pair.sum(axis=(-1, -2))
    total = np.where(pair, dist, 0.0).sum(axis=(-1, -2))
    out: NDArray[np.float64] = np.divide(
        total, count, out=np.zeros_like(total), where=count > 0
    )
    return out


# ------------------------------------------------------------------ per-frame metrics


def closest_approach(r0: ArrayLike, dr: ArrayLike) -> FloatArray:
    """Smallest |r0 + t dr| over t in [0, 1], (..., D), (..., D) -> (...).

    r0: the relative position of two vehicles at the start of an interval, dr: the
    change of it over the interval (both move on straight lines at constant speed).
    """
    r = np.asarray(r0, dtype=np.float64)
    d = np.asarray(dr, dtype=np.float64)
    dd = np.einsum("...d,...d->...", d, d)
    rd = np.einsum("...d,...d->...", r, d)
    t = np.clip(np.divide(-rd, dd, out=np.zeros_like(dd), where=dd > 0.0), 0.0, 1.0)
    c = r + t[..., None] * d
    out: FloatArray = np.sqrt(np.einsum("...d,...d->...", c, c))
    return out


def _square(v: FloatArray) -> FloatArray:
    """|v|^2 over the last axis (written out for the plane: a reduction over an axis of
    2 costs more than the arithmetic)."""
    out: FloatArray = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]
    if v.shape[-1] > 2:
        out = out + (v[..., 2:] * v[..., 2:]).sum(axis=-1)
    return out


def polarisation(velocity: ArrayLike, active: ArrayLike) -> FloatArray:
    """Order parameter |mean over active vehicles of v / |v||, (..., N, D), (..., N) -> (...).

    A vehicle at rest adds a zero vector (it still counts in the mean); 0 with none active.
    """
    v = np.asarray(velocity, dtype=np.float64)
    act = np.asarray(active, dtype=bool)
    speed = np.sqrt(_square(v))
    inv = np.where(act & (speed > 0.0), 1.0 / np.maximum(speed, 1e-300), 0.0)
    total = np.einsum("...nd,...n->...d", v, inv)
    count = act.sum(axis=-1)
    out: FloatArray = np.sqrt(_square(total)) / np.maximum(count, 1)
    return out


_DENSE_COMPONENTS = 32  # up to this many drones, components by boolean matrix squaring
_ROW_GAP = 1.0e9  # third-axis spacing of the episodes in the sparse pair search


def largest_component(
    edges: ArrayLike, active: ArrayLike, i: ArrayLike, j: ArrayLike, dense_up_to: int = _DENSE_COMPONENTS
) -> IntArray:
    """Size of the largest connected component of each row's graph, (L, P), (L, N) -> (L,).

    ``edges[l, p]``: vehicles ``i[p]`` and ``j[p]`` are linked in row l; only active
    vehicles count (an active vehicle alone is a component of 1; 0 if none active).
    Small graphs: reachability by repeated squaring of (adjacency + I); larger ones:
    one scipy ``connected_components`` call over the block-diagonal graph of all rows.
    """
    e = np.asarray(edges, dtype=bool)
    act = np.asarray(active, dtype=bool)
    ii = np.asarray(i, dtype=np.intp)
    jj = np.asarray(j, dtype=np.intp)
    e = e & act[:, ii] & act[:, jj]
    rows, n = act.shape
    if rows == 0 or n == 0:
        return np.zeros(rows, dtype=np.int64)
    if n <= dense_up_to:
        # Reachability: (adjacency + I) squared until paths of n - 1 links are covered.
        flat = np.zeros((rows, n * n), dtype=np.float32)
        flat[:, ii * n + jj] = e
        flat[:, jj * n + ii] = e
        flat[:, np.arange(n) * (n + 1)] = act
        adj = flat.reshape(rows, n, n)
        for _ in range(max(1, math.ceil(math.log2(max(n - 1, 2))))):
            new = np.minimum(adj @ adj, 1.0)
            if new.sum() == adj.sum():  # new >= adj: nothing was added, the closure is complete
                break
            adj = new
        reach = adj @ np.ones(n, dtype=np.float32)  # each vehicle's component size (0 if inactive)
        out: IntArray = np.rint(reach.max(axis=-1)).astype(np.int64)
        return out
    r, p = np.nonzero(e)
    return _components(r * n + ii[p], r * n + jj[p], act)


def _components(a: NDArray[np.intp], b: NDArray[np.intp], act: BoolArray) -> IntArray:
    """Largest component per row of the graph with edges (a, b) over the nodes row * n + i."""
    rows, n = act.shape
    graph = coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(rows * n, rows * n)).tocsr()
    count, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels, weights=act.reshape(-1).astype(np.float64), minlength=count)
    owner = np.zeros(count, dtype=np.intp)
    owner[labels] = np.repeat(np.arange(rows, dtype=np.intp), n)
    best = np.zeros(rows)
    np.maximum.at(best, owner, sizes)
    return best.astype(np.int64)


@dataclass(frozen=True)
class MetricSettings:
    """What the per-frame metrics need to know about the scenario.

    ``near_miss_distance``: a pair of flying drones closer than this (and not closer
    than ``collision_distance``) at a check is a near miss; ``frame_time``: time per
    frame (updates per frame x dt); ``checks_from_frame``: the safety metrics (near
    misses, swept checks) start at the frame the drone-drone crash checks start;
    ``wrap``: the world size when positions wrap (a step across the edge is taken the
    short way round); ``obstacles``: how crashes with obstacles are checked (the swept
    obstacle check is made against obstacle points only; ``columns``, the 3-D worlds'
    obstacles, is not swept). ``dimensions``: 3 = the pair metrics, the path's goal
    distance and the target are in (x, y, z); 2 = in (x, y), whatever the positions carry.
    """

    collision_distance: float
    near_miss_distance: float
    perception_radius: float
    frame_time: float
    checks_from_frame: int
    target: tuple[float, ...]
    arrival_radius: float
    wrap: tuple[float, float] | None = None
    obstacles: Literal["none", "points", "shapes", "columns"] = "none"  # swept obstacle checks: points only
    dimensions: int = 2


class FrameMetrics:
    """Accumulates the per-frame metrics of a batch of episodes, vectorised over the batch.

    Call :meth:`frame` once per frame after the crash checks and arrivals, with the
    original-batch rows still running (``live``), and :meth:`keep` when rows leave;
    :meth:`fields` gives a finished row's :class:`EpisodeResult` fields. Pair metrics use
    (x, y), as the crash checks do ((x, y, z) with ``settings.dimensions`` 3). The swept
    check looks at the pairs whose frame distance is within the episode's running swept
    minimum (or the collision distance, if larger) plus twice the longest step of the
    frame: no other pair can come closer,
    so the figures are exact, and only a few pairs are checked per frame.
    """

    # From this many drones on, pairs come from a k-d tree within the largest radius any
    # metric needs (the dense (B, N(N-1)/2) arrays grow as N^2); the figures are the same.
    sparse_from = 128

    def __init__(self, settings: MetricSettings, start: ArrayLike) -> None:
        pos = np.array(start, dtype=np.float64)
        b, n = pos.shape[:2]
        self.settings = settings
        self.n = n
        self.sparse = n >= self.sparse_from
        empty = np.zeros(0, dtype=np.intp)
        self.i, self.j = (empty, empty) if self.sparse else np.triu_indices(n, 1)
        self.prev = pos  # live-row order
        self.dims = 3 if settings.dimensions == 3 else 2
        target = np.asarray(settings.target, dtype=np.float64)[: self.dims]
        to_goal = np.linalg.norm(pos[..., : self.dims] - target, axis=-1) - settings.arrival_radius
        self.goal_distance = np.maximum(to_goal, 0.0)  # straight line from the start to the goal disc
        self.path = np.zeros((b, n))
        self.arrival_frame = np.zeros((b, n), dtype=np.int64)  # 0 = has not arrived
        self.near_frames = np.zeros(b, dtype=np.int64)
        self.near_events = np.zeros(b, dtype=np.int64)
        self.swept_min = np.full(b, np.inf)
        self.swept_hits = np.zeros(b, dtype=np.int64)
        self.obstacle_hits = np.zeros(b, dtype=np.int64)
        self.order_sum = np.zeros(b)
        self.connected_sum = np.zeros(b)
        self.compact_sum = np.zeros(b)
        self.multi_frames = np.zeros(b, dtype=np.int64)
        self.near_prev = np.zeros((b, self.i.size), dtype=bool)  # dense: live-row order
        self.near_keys = np.zeros(0, dtype=np.int64)  # sparse: (row * n + i) * n + j, sorted
        self.wrap = None if settings.wrap is None else np.asarray(settings.wrap, dtype=np.float64)

    def frame(
        self,
        live: NDArray[np.intp],
        frame: int,
        position: FloatArray,
        velocity: FloatArray,
        checked: BoolArray,
        flying: BoolArray,
        arrived: BoolArray,
        compactness: FloatArray,
        obstacle_d2: FloatArray | None = None,
        obstacle_points: FloatArray | None = None,
        obstacle_all_points: FloatArray | None = None,
        obstacle_radius: float = math.inf,
    ) -> None:
        """One frame: ``checked`` = flying at the crash checks (and so through the frame's
        interval), ``flying`` = still flying after crashes and arrivals, ``arrived`` =
        arrived at this frame, ``compactness`` = the frame's mean pairwise distance.

        Obstacle points: ``obstacle_points`` (live rows, K, 2) the points the crash check
        used, which hold every point within ``obstacle_radius`` of a drone, ``obstacle_d2``
        (live rows, N) the squared distance from each drone to the nearest of them, and
        ``obstacle_all_points`` (original rows, K', 2) every point of each episode (both
        padded far away).
        """
        step = position - self.prev
        if self.wrap is not None and (np.abs(step[..., :2]) > self.wrap / 2.0).any():
            step[..., :2] -= self.wrap * np.round(step[..., :2] / self.wrap)
        moved = np.where(checked, np.sqrt(_square(step)), 0.0)
        self.path[live] += moved
        if arrived.any():
            self.arrival_frame[live] = np.where(arrived, frame, self.arrival_frame[live])
        if obstacle_d2 is not None and obstacle_points is not None:
            self._swept_obstacles(live, position, step, moved, checked, obstacle_d2, obstacle_points,
                                  obstacle_all_points, obstacle_radius)
        checking = frame >= self.settings.checks_from_frame
        if self.sparse:
            lcc = self._pairs_sparse(live, checking, position, step, moved, checked, flying)
        else:
            lcc = self._pairs_dense(live, checking, position, step, moved, checked, flying)
        flying_count = flying.sum(axis=1)
        multi = flying_count >= 2
        if multi.any():
            connected = lcc / np.maximum(flying_count, 1)
            order = polarisation(velocity, flying)
            if multi.all():
                self.connected_sum[live] += connected
                self.order_sum[live] += order
                self.compact_sum[live] += compactness
            else:
                self.connected_sum[live] += np.where(multi, connected, 0.0)
                self.order_sum[live] += np.where(multi, order, 0.0)
                self.compact_sum[live] += np.where(multi, compactness, 0.0)
            self.multi_frames[live] += multi
        self.prev = position.copy()

    def _swept_obstacles(
        self,
        live: NDArray[np.intp],
        position: FloatArray,
        step: FloatArray,
        moved: FloatArray,
        checked: BoolArray,
        d2: FloatArray,
        near_points: FloatArray,
        all_points: FloatArray | None,
        radius: float,
    ) -> None:
        """Drone-intervals whose segment passes closer than the collision distance to an
        obstacle point. Only a drone whose frame sample is within the collision distance
        plus its step of a point can; such a point is among the crash check's
        ``near_points`` while that distance is under ``radius``, else among ``all_points``."""
        cd = self.settings.collision_distance
        reach = cd + moved
        far = checked & (reach >= radius) if all_points is not None else np.zeros_like(checked)
        near = checked & (d2 < reach * reach) & ~far
        for mask, points, original_rows in ((near, near_points, False), (far, all_points, True)):
            if points is None or not mask.any():
                continue
            r, c = np.nonzero(mask)
            pts = points[live[r]] if original_rows else points[r]
            sx, sy = step[r, c, 0][:, None], step[r, c, 1][:, None]
            r0x = position[r, c, 0][:, None] - pts[..., 0] - sx  # from the point to the segment's start
            r0y = position[r, c, 1][:, None] - pts[..., 1] - sy
            t = np.clip(-(r0x * sx + r0y * sy) / np.maximum(sx * sx + sy * sy, 1e-300), 0.0, 1.0)
            cx, cy = r0x + t * sx, r0y + t * sy
            hit = (cx * cx + cy * cy).min(axis=1) < cd * cd
            self.obstacle_hits[live] += np.bincount(r[hit], minlength=live.size)

    def _pairs_dense(
        self,
        live: NDArray[np.intp],
        checking: bool,
        position: FloatArray,
        step: FloatArray,
        moved: FloatArray,
        checked: BoolArray,
        flying: BoolArray,
    ) -> IntArray:
        """Near misses and swept checks over every pair; returns the largest components."""
        s = self.settings
        i, j = self.i, self.j
        x, y = position[..., 0], position[..., 1]
        dx = x[:, i] - x[:, j]
        dy = y[:, i] - y[:, j]
        d2 = dx * dx + dy * dy
        dz: FloatArray | None = None
        if self.dims == 3:
            z = position[..., 2]
            dz = z[:, i] - z[:, j]
            d2 = d2 + dz * dz
        if checking and i.size:
            pair = checked[:, i] & checked[:, j]
            near = pair & (d2 >= s.collision_distance**2) & (d2 < s.near_miss_distance**2)
            self.near_frames[live] += near.sum(axis=1)
            self.near_events[live] += (near & ~self.near_prev).sum(axis=1)
            self.near_prev = near
            self._swept(live, step, moved, pair, dx, dy, d2, dz)
        return largest_component(d2 < s.perception_radius**2, flying, i, j)

    def _pairs_sparse(
        self,
        live: NDArray[np.intp],
        checking: bool,
        position: FloatArray,
        step: FloatArray,
        moved: FloatArray,
        checked: BoolArray,
        flying: BoolArray,
    ) -> IntArray:
        """The same as :meth:`_pairs_dense` over the pairs a k-d tree finds within the
        largest radius needed (episodes kept apart on a third axis)."""
        s = self.settings
        n = self.n
        count = live.size
        r, c = np.nonzero(checked)  # row-major: within a row, tree index order = drone order
        if r.size == 0:
            if checking:
                self.near_keys = np.zeros(0, dtype=np.int64)
            return np.zeros(count, dtype=np.int64)
        pts = np.column_stack([position[r, c, k] for k in range(self.dims)] + [r * _ROW_GAP])
        tree = cKDTree(pts)
        radius = s.perception_radius
        reach = np.zeros(count)
        if checking:
            nearest = tree.query(pts, k=2)[0][:, 1]
            nearest = np.where(nearest < _ROW_GAP / 2.0, nearest, np.inf)
            frame_min = np.full(count, np.inf)
            np.minimum.at(frame_min, r, nearest)
            bound = np.maximum(s.collision_distance, np.minimum(self.swept_min[live], frame_min))
            reach = (bound + 2.0 * moved.max(axis=1)) * (1.0 + 1e-9)  # slack: the tree's own rounding
            finite = reach[np.isfinite(reach)]
            radius = max(radius, s.near_miss_distance, float(finite.max()) if finite.size else 0.0)
        ab = tree.query_pairs(min(radius * (1.0 + 1e-9), _ROW_GAP / 4.0), output_type="ndarray")
        pr, pi, pj = r[ab[:, 0]], c[ab[:, 0]], c[ab[:, 1]]
        dx = position[pr, pi, 0] - position[pr, pj, 0]
        dy = position[pr, pi, 1] - position[pr, pj, 1]
        d2 = dx * dx + dy * dy
        dz = np.zeros(0)
        if self.dims == 3:
            dz = position[pr, pi, 2] - position[pr, pj, 2]
            d2 = d2 + dz * dz
        if checking:
            near = (d2 >= s.collision_distance**2) & (d2 < s.near_miss_distance**2)
            keys = ((pr[near] * n + pi[near]) * n + pj[near]).astype(np.int64)
            self.near_frames[live] += np.bincount(pr[near], minlength=count)
            fresh = ~np.isin(keys, self.near_keys)
            self.near_events[live] += np.bincount(pr[near][fresh], minlength=count)
            self.near_keys = np.sort(keys)
            frame_min = np.full(count, np.inf)  # exact, from the pairs (the nearest is among them)
            np.minimum.at(frame_min, pr, np.sqrt(d2))
            cand = d2 < (reach * reach)[pr]
            best = frame_min
            if cand.any():
                qr, qi, qj = pr[cand], pi[cand], pj[cand]
                ex = step[qr, qi, 0] - step[qr, qj, 0]
                ey = step[qr, qi, 1] - step[qr, qj, 1]
                rx = dx[cand] - ex
                ry = dy[cand] - ey
                ee = ex * ex + ey * ey
                re = rx * ex + ry * ey
                if self.dims == 3:
                    ez = step[qr, qi, 2] - step[qr, qj, 2]
                    rz = dz[cand] - ez
                    ee = ee + ez * ez
                    re = re + rz * ez
                t = np.clip(-re / np.maximum(ee, 1e-300), 0.0, 1.0)
                cx, cy = rx + t * ex, ry + t * ey
                c2 = cx * cx + cy * cy
                if self.dims == 3:
                    cz = rz + t * ez
                    c2 = c2 + cz * cz
                dist = np.sqrt(c2)
                np.minimum.at(best, qr, dist)
                self.swept_hits[live] += np.bincount(qr[dist < s.collision_distance], minlength=count)
            self.swept_min[live] = np.minimum(self.swept_min[live], best)
        links = (d2 < s.perception_radius**2) & flying[pr, pi] & flying[pr, pj]
        return _components(pr[links] * n + pi[links], pr[links] * n + pj[links], flying)

    def _swept(
        self,
        live: NDArray[np.intp],
        step: FloatArray,
        moved: FloatArray,
        pair: BoolArray,
        dx: FloatArray,
        dy: FloatArray,
        d2: FloatArray,
        dz: FloatArray | None = None,
    ) -> None:
        """Each drone moves on the segment that ends where it is at the frame (a step
        across a wrapping edge starts just outside it), so the end is the frame's sample."""
        s = self.settings
        frame_min = np.sqrt(np.where(pair, d2, np.inf).min(axis=1))
        longest = moved.max(axis=1)
        bound = np.maximum(s.collision_distance, np.minimum(self.swept_min[live], frame_min))
        reach = bound + 2.0 * longest
        rows, p = np.nonzero(pair & (d2 < (reach * reach)[:, None]))
        best = frame_min
        if rows.size:
            pi, pj = self.i[p], self.j[p]
            sx, sy = step[..., 0], step[..., 1]
            ex = sx[rows, pi] - sx[rows, pj]
            ey = sy[rows, pi] - sy[rows, pj]
            rx = dx[rows, p] - ex
            ry = dy[rows, p] - ey
            ee = ex * ex + ey * ey
            re = rx * ex + ry * ey
            if dz is not None:  # 3-D
                ez = step[rows, pi, 2] - step[rows, pj, 2]
                rz = dz[rows, p] - ez
                ee = ee + ez * ez
                re = re + rz * ez
            t = np.clip(-re / np.maximum(ee, 1e-300), 0.0, 1.0)  # ee = 0: t = 0
            cx, cy = rx + t * ex, ry + t * ey
            c2 = cx * cx + cy * cy
            if dz is not None:
                cz = rz + t * ez
                c2 = c2 + cz * cz
            dist = np.sqrt(c2)
            # rows come sorted out of nonzero: reduce each row's run of candidates
            first = np.ones(rows.size, dtype=bool)
            np.not_equal(rows[1:], rows[:-1], out=first[1:])
            starts = np.flatnonzero(first)
            owner = rows[starts]
            best = frame_min.copy()
            best[owner] = np.minimum(best[owner], np.minimum.reduceat(dist, starts))
            self.swept_hits[live] += np.bincount(rows, weights=dist < s.collision_distance,
                                                 minlength=live.size).astype(np.int64)
        self.swept_min[live] = np.minimum(self.swept_min[live], best)

    def keep(self, rows: NDArray[np.intp]) -> None:
        """Only these live rows go on (positions within the live rows)."""
        if self.sparse and self.near_keys.size:
            n2 = self.n * self.n
            renumber = np.full(self.prev.shape[0], -1, dtype=np.int64)
            renumber[rows] = np.arange(rows.size)
            new_row = renumber[self.near_keys // n2]
            kept = new_row >= 0
            self.near_keys = np.sort(new_row[kept] * n2 + self.near_keys[kept] % n2)
        self.prev = self.prev[rows]
        self.near_prev = self.near_prev[rows]

    def fields(self, row: int) -> dict[str, Any]:
        """The metric fields of :class:`EpisodeResult` for original-batch row ``row``."""
        arr = self.arrival_frame[row] > 0
        mf = int(self.multi_frames[row])
        path = self.path[row, arr]
        goal = self.goal_distance[row, arr]
        eff = np.divide(goal, path, out=np.ones_like(path), where=path > 0.0)
        return {
            "near_misses": int(self.near_frames[row]),
            "near_miss_events": int(self.near_events[row]),
            "swept_min_separation": float(self.swept_min[row]),
            "swept_collisions": int(self.swept_hits[row]),
            "swept_obstacle_collisions": None
            if self.settings.obstacles in ("shapes", "columns")
            else int(self.obstacle_hits[row]),
            "polarisation": float(self.order_sum[row] / mf) if mf else math.nan,
            "connectivity": float(self.connected_sum[row] / mf) if mf else math.nan,
            "compactness_two_or_more": float(self.compact_sum[row] / mf) if mf else math.nan,
            "success_rate": float(arr.mean()) if self.n else math.nan,
            "time_to_goal": float(self.arrival_frame[row, arr].mean() * self.settings.frame_time)
            if arr.any()
            else math.nan,
            "path_length": float(path.mean()) if arr.any() else math.nan,
            "path_efficiency": float(eff.mean()) if arr.any() else math.nan,
        }


# ------------------------------------------------------------------ episodes and summaries

# Metrics summarised per cell (over the counted episodes) and paired between cells.
METRICS: tuple[str, ...] = (
    "min_separation",
    "swept_min_separation",
    "near_misses",
    "near_miss_events",
    "swept_collisions",
    "swept_obstacle_collisions",
    "polarisation",
    "connectivity",
    "success_rate",
    "time_to_goal",
    "path_length",
    "path_efficiency",
    "compactness_two_or_more",
)
# EpisodeResult fields that are null in JSON when not finite, and what null reads back as.
_INF_WHEN_NULL = frozenset({"min_separation", "swept_min_separation"})
_NAN_WHEN_NULL = frozenset(
    {"polarisation", "connectivity", "success_rate", "time_to_goal", "path_length",
     "path_efficiency", "compactness_two_or_more"}
)


def _same(a: Any, b: Any) -> bool:
    """Equality with NaN equal to NaN (a metric with nothing to measure is NaN)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's figures.

    ``compactness``: mean over the episode's frames of the frame's mean pairwise
    distance (by ``procedure.compactness``: ``authors`` counts a frame with one drone
    left as 0, ``two_or_more`` scores only frames with at least two);
    ``crashed`` = ``crashed_obstacle`` + ``crashed_drone`` (a drone that hit
    both counts once, as an obstacle crash); ``capped``: the frame cap ended it.
    ``min_separation``: the smallest true distance between two flying drones at the
    crash checks from ``drone_collisions_from_frame`` on (inf if no pair was checked;
    null in JSON); ``guard_interventions``: drone-updates the guard changed a command.

    The metrics (docs/experiments.md, "Metrics"; NaN where there is nothing to
    measure, null in JSON): ``near_misses`` (pair-frames closer than the near-miss
    distance but not crashed) and ``near_miss_events`` (times a pair came that close),
    ``swept_min_separation`` and ``swept_collisions`` (closest approach of two drones
    moving straight between frames; pair-intervals closer than the collision
    distance), ``swept_obstacle_collisions`` (drone-intervals passing closer than that
    to an obstacle point; None when crashes are checked against shapes),
    ``polarisation``, ``connectivity`` (largest component within the
    perception radius over the drones flying), ``compactness_two_or_more``: averaged
    over the frames with at least two drones flying; ``success_rate`` (arrived / drones),
    and over the drones that arrived: ``time_to_goal``, ``path_length``, ``path_efficiency``.
    """

    index: int
    compactness: float
    crashed: int
    crashed_obstacle: int
    crashed_drone: int
    arrived: int
    frames: int
    capped: bool
    min_separation: float = math.inf
    guard_interventions: int = 0
    near_misses: int = 0
    near_miss_events: int = 0
    swept_min_separation: float = math.inf
    swept_collisions: int = 0
    swept_obstacle_collisions: int | None = None
    polarisation: float = math.nan
    connectivity: float = math.nan
    compactness_two_or_more: float = math.nan
    success_rate: float = math.nan
    time_to_goal: float = math.nan
    path_length: float = math.nan
    path_efficiency: float = math.nan

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EpisodeResult):
            return NotImplemented
        return all(_same(a, b) for a, b in zip(astuple(self), astuple(other), strict=True))

    def __hash__(self) -> int:
        return hash((self.index, self.frames, self.arrived, self.crashed))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in _INF_WHEN_NULL | _NAN_WHEN_NULL:
            d[key] = _finite_or_none(d[key])
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeResult:
        """Reads files from before any of the optional fields existed (they default)."""
        extra: dict[str, Any] = {}
        for f in fields(cls)[10:]:  # the metrics, after guard_interventions (read below)
            if f.name not in data:
                continue
            value = data[f.name]
            if f.name in _INF_WHEN_NULL:
                extra[f.name] = _float_or_inf(value)
            elif f.name in _NAN_WHEN_NULL:
                extra[f.name] = math.nan if value is None else float(value)
            elif value is None:
                extra[f.name] = None
            else:
                extra[f.name] = int(value)
        return cls(
            index=int(data["index"]),
            compactness=float(data["compactness"]),
            crashed=int(data["crashed"]),
            crashed_obstacle=int(data["crashed_obstacle"]),
            crashed_drone=int(data["crashed_drone"]),
            arrived=int(data["arrived"]),
            frames=int(data["frames"]),
            capped=bool(data["capped"]),
            min_separation=_float_or_inf(data.get("min_separation")),
            guard_interventions=int(data.get("guard_interventions", 0)),
            **extra,
        )


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _float_or_inf(value: Any) -> float:
    """JSON null (or a file from before the field existed) is inf: no pair was checked."""
    if value is None:
        return math.inf
    v = float(value)
    return math.inf if math.isnan(v) else v


def _nan_if_none(value: Any) -> float:
    return math.nan if value is None else float(value)


@dataclass(frozen=True)
class MetricSummary:
    """One metric over episodes: how many had a finite value (``n``), their mean, sd,
    Student-t 95% CI of the mean, and 5th / 50th / 95th percentiles (NaN if none)."""

    n: int
    mean: float
    sd: float
    ci95: tuple[float, float]
    p05: float
    p50: float
    p95: float

    @classmethod
    def of(cls, values: Sequence[float]) -> MetricSummary:
        arr = np.asarray(values, dtype=np.float64)
        arr = arr[np.isfinite(arr)]
        mean, sd, ci = _mean_ci(arr)
        if arr.size:
            p05, p50, p95 = (float(v) for v in np.percentile(arr, [5.0, 50.0, 95.0]))
        else:
            p05 = p50 = p95 = math.nan
        return cls(int(arr.size), mean, sd, ci, p05, p50, p95)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "mean": _finite_or_none(self.mean),
            "sd": _finite_or_none(self.sd),
            "ci95": [_finite_or_none(self.ci95[0]), _finite_or_none(self.ci95[1])],
            "p05": _finite_or_none(self.p05),
            "p50": _finite_or_none(self.p50),
            "p95": _finite_or_none(self.p95),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MetricSummary:
        lo, hi = data["ci95"]
        return cls(
            n=int(data["n"]),
            mean=_nan_if_none(data["mean"]),
            sd=_nan_if_none(data["sd"]),
            ci95=(_nan_if_none(lo), _nan_if_none(hi)),
            p05=_nan_if_none(data["p05"]),
            p50=_nan_if_none(data["p50"]),
            p95=_nan_if_none(data["p95"]),
        )


@dataclass(frozen=True)
class Summary:
    """Figures over the counted episodes (all, or only uncapped ones) plus totals over all.

    Over every episode: ``crashed_drone_all`` (drone-drone crashes), ``min_separation``
    (the smallest episode minimum; inf if none), ``min_separation_mean`` (their mean),
    ``guard_interventions``, ``near_misses_all`` and ``swept_collisions_all``.
    ``metrics``: a :class:`MetricSummary` per name of ``METRICS``, over the counted
    episodes (empty in a file from before the metrics).
    """

    episodes: int
    counted: int
    capped: int
    compactness_mean: float
    compactness_sd: float
    compactness_ci95: tuple[float, float]
    crashed: int
    crashed_all: int
    arrived: int
    arrived_all: int
    mean_frames: float
    crashed_drone_all: int = 0
    min_separation: float = math.inf
    min_separation_mean: float = math.nan
    guard_interventions: int = 0
    near_misses_all: int = 0
    swept_collisions_all: int = 0
    metrics: dict[str, MetricSummary] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["compactness_ci95"] = list(self.compactness_ci95)
        d["min_separation"] = _finite_or_none(self.min_separation)
        d["metrics"] = {k: m.to_dict() for k, m in self.metrics.items()}
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Summary:
        lo, hi = data["compactness_ci95"]
        return cls(
            episodes=int(data["episodes"]),
            counted=int(data["counted"]),
            capped=int(data["capped"]),
            compactness_mean=float(data["compactness_mean"]),
            compactness_sd=float(data["compactness_sd"]),
            compactness_ci95=(float(lo), float(hi)),
            crashed=int(data["crashed"]),
            crashed_all=int(data["crashed_all"]),
            arrived=int(data["arrived"]),
            arrived_all=int(data["arrived_all"]),
            mean_frames=float(data["mean_frames"]),
            crashed_drone_all=int(data.get("crashed_drone_all", 0)),
            min_separation=_float_or_inf(data.get("min_separation")),
            min_separation_mean=float(data.get("min_separation_mean", math.nan)),
            guard_interventions=int(data.get("guard_interventions", 0)),
            near_misses_all=int(data.get("near_misses_all", 0)),
            swept_collisions_all=int(data.get("swept_collisions_all", 0)),
            metrics={k: MetricSummary.from_dict(v) for k, v in (data.get("metrics") or {}).items()},
        )


def _value(r: EpisodeResult, name: str) -> float:
    """A metric of an episode as a float; NaN when not measured (None)."""
    v = getattr(r, name)
    return math.nan if v is None else float(v)


def _mean_ci(values: NDArray[np.float64]) -> tuple[float, float, tuple[float, float]]:
    n = values.size
    if n == 0:
        return math.nan, math.nan, (math.nan, math.nan)
    mean = float(values.mean())
    if n == 1:
        return mean, math.nan, (math.nan, math.nan)
    sd = float(values.std(ddof=1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean, sd, (mean - half, mean + half)


def summarize(results: Sequence[EpisodeResult], exclude_capped: bool) -> Summary:
    """Summary of episodes; with ``exclude_capped`` the capped ones are left out of the
    mean, of ``crashed``/``arrived`` and of ``metrics`` (as the authors' result files
    did), but still counted in ``capped``, ``crashed_all`` and ``arrived_all``."""
    counted = [r for r in results if not (exclude_capped and r.capped)]
    comp = np.array([r.compactness for r in counted], dtype=np.float64)
    mean, sd, ci = _mean_ci(comp[np.isfinite(comp)])  # NaN: two_or_more with no such frame
    seps = [r.min_separation for r in results if math.isfinite(r.min_separation)]
    return Summary(
        episodes=len(results),
        counted=len(counted),
        capped=sum(r.capped for r in results),
        compactness_mean=mean,
        compactness_sd=sd,
        compactness_ci95=ci,
        crashed=sum(r.crashed for r in counted),
        crashed_all=sum(r.crashed for r in results),
        arrived=sum(r.arrived for r in counted),
        arrived_all=sum(r.arrived for r in results),
        mean_frames=float(np.mean([r.frames for r in results])) if results else math.nan,
        crashed_drone_all=sum(r.crashed_drone for r in results),
        min_separation=min(seps, default=math.inf),
        min_separation_mean=float(np.mean(seps)) if seps else math.nan,
        guard_interventions=sum(r.guard_interventions for r in results),
        near_misses_all=sum(r.near_misses for r in results),
        swept_collisions_all=sum(r.swept_collisions for r in results),
        metrics={name: MetricSummary.of([_value(r, name) for r in counted]) for name in METRICS},
    )


def paired_difference(
    a: Sequence[EpisodeResult],
    b: Sequence[EpisodeResult],
    exclude_capped: bool,
    metric: str = "compactness",
) -> tuple[int, float, tuple[float, float]]:
    """Mean of (a - b) of ``metric`` over episodes present in both (paired by index).

    Returns (pairs, mean difference, 95% CI); pairs with a capped side are dropped
    when ``exclude_capped``, and so are pairs where either value is not finite.
    """
    bi = {r.index: r for r in b}
    diffs = []
    for ra in a:
        rb = bi.get(ra.index)
        if rb is None or (exclude_capped and (ra.capped or rb.capped)):
            continue
        va, vb = _value(ra, metric), _value(rb, metric)
        if math.isfinite(va) and math.isfinite(vb):
            diffs.append(va - vb)
    arr = np.array(diffs, dtype=np.float64)
    mean, _, ci = _mean_ci(arr)
    return int(arr.size), mean, ci


def paired_differences(
    a: Sequence[EpisodeResult], b: Sequence[EpisodeResult], exclude_capped: bool
) -> dict[str, tuple[int, float, tuple[float, float]]]:
    """:func:`paired_difference` of compactness and of every name in ``METRICS``."""
    return {m: paired_difference(a, b, exclude_capped, m) for m in ("compactness", *METRICS)}
