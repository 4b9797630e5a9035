"""The simulated world: obstacle fields, seeded layouts, collisions, arrival, world edges.

This module owns what the world contains and what counts as hitting it, shared by
the fast-time experiments and the MAVLink SITL. Everything is 2-D on the horizontal
plane (x/y = north/east metres in the SITL, paper units in the experiments);
positions may carry a third axis, which is ignored for horizontal tests unless a
function is asked for ``dims=3`` (the 3-D experiments). In a 3-D world every obstacle
is a vertical column over its 2-D shape, from the ground to a height
(:func:`column_distance`, :func:`column_collisions`, :func:`column_points`).

An :class:`ObstacleField` keeps two views of its shapes: sampled ``points`` (K, 2),
which is what the flocking law's avoidance rule sees, and the exact geometry
(polygon edges, circles, point obstacles) for collision tests. Fields may carry a
leading batch axis (one field per episode, padded with far-away points and
degenerate edges) so that many episodes are tested in one call.
``collide_with="points"`` makes collisions use the sampled points only, as the
paper's program did.

The paper's generator (``paper_layout``) follows ../shared/docs/reproduction.md:
8 diamonds of 36 points each with the left vertex at integer (w, h), w in
[200, 950], h in [200, 450], plus two point walls by the target corner, 383 points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmctl.obstacles import Circle, Diamond, PointSet, Shape

__all__ = [
    "PAPER_ARRIVAL_RADIUS",
    "PAPER_COLLISION_DISTANCE",
    "PAPER_START_REGION",
    "PAPER_TARGET",
    "PAPER_WORLD_SIZE",
    "CollideWith",
    "EdgeMode",
    "ObstacleField",
    "WorldEdges",
    "arrivals",
    "column_collisions",
    "column_distance",
    "column_points",
    "drone_collisions",
    "paper_layout",
    "paper_walls",
    "random_starts",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
EdgeMode = Literal["wrap", "walls", "open"]
CollideWith = Literal["shapes", "points"]

PAPER_WORLD_SIZE: tuple[float, float] = (1200.0, 700.0)
PAPER_TARGET: tuple[float, float] = (1150.0, 650.0)
PAPER_START_REGION: tuple[float, float, float, float] = (30.0, 30.0, 200.0, 116.7)
PAPER_ARRIVAL_RADIUS = 50.0
#: The authors' code crashed drones closer than 9 units; the paper says 8.
PAPER_COLLISION_DISTANCE = 9.0

# Padding for batched fields: far enough that no rule or collision test reaches it,
# small enough that squared distances stay finite.
_FAR = 1.0e9


def _xy(positions: ArrayLike) -> FloatArray:
    arr = np.asarray(positions, dtype=np.float64)
    return arr[..., :2]


@dataclass(frozen=True, eq=False)
class ObstacleField:
    """Obstacles as avoidance points plus exact collision geometry, optionally batched.

    Arrays (leading batch axes ``...`` shared by all, possibly none):
    ``points`` (..., K, 2) sampled for avoidance; ``solid_points`` (..., Q, 2) point
    obstacles (PointSet shapes); ``segments`` (..., S, 2, 2) polygon edges with
    ``segment_polygon`` (..., S) the polygon index of each edge; ``circles`` (..., C, 3)
    rows (x, y, radius); ``polygon_count`` polygons per field (padded).
    """

    points: FloatArray
    solid_points: FloatArray
    segments: FloatArray
    segment_polygon: NDArray[np.int64]
    polygon_count: int
    circles: FloatArray
    collide_with: CollideWith = "shapes"
    shapes: tuple[Shape, ...] = ()

    # ------------------------------------------------------------ building
    @classmethod
    def empty(cls) -> ObstacleField:
        return cls.from_shapes([])

    @classmethod
    def from_shapes(
        cls,
        shapes: Sequence[Shape],
        spacing: float = 5.0,
        collide_with: CollideWith = "shapes",
        points: ArrayLike | None = None,
    ) -> ObstacleField:
        """Sample every shape's outline every ``spacing``; ``points`` overrides the sampling."""
        sampled: list[FloatArray] = []
        solid: list[FloatArray] = []
        segs: list[FloatArray] = []
        seg_poly: list[NDArray[np.int64]] = []
        circles: list[list[float]] = []
        n_poly = 0
        for shape in shapes:
            if points is None:
                sampled.append(np.asarray(shape.boundary_points(spacing), dtype=np.float64))
            if isinstance(shape, PointSet):
                solid.append(shape.points)
            elif isinstance(shape, Circle):
                circles.append([float(shape.center[0]), float(shape.center[1]), shape.radius])
            else:
                verts = shape.polygon_vertices()
                if verts is None:
                    raise TypeError(f"unsupported shape for collisions: {shape!r}")
                segs.append(np.stack([verts, np.roll(verts, -1, axis=0)], axis=1))
                seg_poly.append(np.full(len(verts), n_poly, dtype=np.int64))
                n_poly += 1
        pts = (
            np.asarray(points, dtype=np.float64).reshape(-1, 2)
            if points is not None
            else (np.concatenate(sampled) if sampled else np.zeros((0, 2)))
        )
        return cls(
            points=pts,
            solid_points=np.concatenate(solid) if solid else np.zeros((0, 2)),
            segments=np.concatenate(segs) if segs else np.zeros((0, 2, 2)),
            segment_polygon=np.concatenate(seg_poly) if seg_poly else np.zeros(0, np.int64),
            polygon_count=n_poly,
            circles=np.array(circles, dtype=np.float64).reshape(-1, 3),
            collide_with=collide_with,
            shapes=tuple(shapes),
        )

    @classmethod
    def stack(cls, fields: Sequence[ObstacleField]) -> ObstacleField:
        """One batched field (E, ...) from E unbatched fields, padding with inert entries."""
        if not fields:
            raise ValueError("stack needs at least one field")
        modes = {f.collide_with for f in fields}
        if len(modes) != 1:
            raise ValueError("cannot stack fields with different collide_with")

        def pad(arrays: list[FloatArray], tail: tuple[int, ...], fill: float) -> FloatArray:
            k = max(a.shape[0] for a in arrays)
            out = np.full((len(arrays), k, *tail), fill, dtype=np.float64)
            for i, a in enumerate(arrays):
                out[i, : a.shape[0]] = a
            return out

        circles = pad([f.circles for f in fields], (3,), _FAR)
        circles[..., 2] = np.where(circles[..., 2] == _FAR, 0.0, circles[..., 2])
        seg_count = max(f.segments.shape[0] for f in fields)
        seg_poly = np.zeros((len(fields), seg_count), dtype=np.int64)
        for i, f in enumerate(fields):
            seg_poly[i, : f.segment_polygon.shape[0]] = f.segment_polygon
        return cls(
            points=pad([f.points for f in fields], (2,), _FAR),
            solid_points=pad([f.solid_points for f in fields], (2,), _FAR),
            # Padded edges are single far points: horizontal, so they never cross a ray.
            segments=pad([f.segments for f in fields], (2, 2), _FAR),
            segment_polygon=seg_poly,
            polygon_count=max(f.polygon_count for f in fields),
            circles=circles,
            collide_with=fields[0].collide_with,
        )

    def take(self, indices: ArrayLike) -> ObstacleField:
        """The fields of a batched field at ``indices`` along its (single) batch axis."""
        idx = np.asarray(indices, dtype=np.intp)
        if len(self.batch_shape) != 1:
            raise ValueError(f"take needs a field with one batch axis, got {self.batch_shape}")
        return ObstacleField(
            points=self.points[idx],
            solid_points=self.solid_points[idx],
            segments=self.segments[idx],
            segment_polygon=self.segment_polygon[idx],
            polygon_count=self.polygon_count,
            circles=self.circles[idx],
            collide_with=self.collide_with,
        )

    # ------------------------------------------------------------ queries
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.points.shape[:-2]

    def distance(self, positions: ArrayLike) -> FloatArray:
        """Distance from each position (..., N, D) to the nearest obstacle; (..., N).

        Batch axes of the field align with the leading axes of ``positions``. With
        ``collide_with="points"`` only the sampled points count; otherwise the exact
        shapes (0 inside a polygon or circle). inf when the field is empty.
        """
        xy = _xy(positions)
        if self.collide_with == "points":
            return _min_point_distance(xy, self.points)
        best = _min_point_distance(xy, self.solid_points)
        if self.circles.shape[-2] > 0:
            c = self.circles[..., None, :, :]  # (..., 1, C, 3)
            d = np.linalg.norm(xy[..., :, None, :] - c[..., :2], axis=-1) - c[..., 2]
            best = np.minimum(best, np.maximum(d, 0.0).min(axis=-1))
        if self.segments.shape[-3] > 0:
            best = np.minimum(best, self._polygon_distance(xy))
        return best

    def collides(self, positions: ArrayLike, collision_distance: float) -> BoolArray:
        """True where a position is closer than ``collision_distance`` to an obstacle.

        The same verdict as ``distance(positions) < collision_distance``, bit for bit; for
        many positions and polygon edges (beyond ``DENSE_SEGMENT_PAIRS`` per field) each
        position is tested against the polygons whose bounding circle it is near only.
        """
        xy = _xy(positions)
        segs = self.segments.shape[-3]
        lead, field_lead = xy.shape[:-2], self.segments.shape[:-3]
        if (self.collide_with == "points" or segs == 0 or xy.shape[-2] * segs <= DENSE_SEGMENT_PAIRS
                or field_lead not in ((), lead)):
            hit: BoolArray = self.distance(positions) < collision_distance
            return hit
        cd = collision_distance
        out = _min_point_distance(xy, self.solid_points) < cd
        if self.circles.shape[-2] > 0:
            c = self.circles[..., None, :, :]
            d = np.linalg.norm(xy[..., :, None, :] - c[..., :2], axis=-1) - c[..., 2]
            out |= np.maximum(d, 0.0).min(axis=-1) < cd
        flat = xy.reshape(-1, *xy.shape[-2:])
        hits = out.reshape(flat.shape[:-1])
        for row in range(flat.shape[0]):
            at = (row,) if field_lead else ()
            f_row = np.unravel_index(row, lead) if field_lead and len(lead) > 1 else at
            hits[row] |= _near_polygon_hits(flat[row], self.segments[f_row], self.segment_polygon[f_row], cd)
        return hits.reshape(out.shape)

    def _polygon_distance(self, xy: FloatArray) -> FloatArray:
        seg = self.segments[..., None, :, :, :]  # (..., 1, S, 2, 2)
        a = seg[..., 0, :]
        b = seg[..., 1, :]
        p = xy[..., :, None, :]  # (..., N, 1, 2)
        ab = b - a
        denom = np.sum(ab * ab, axis=-1)
        t = np.sum((p - a) * ab, axis=-1) / np.where(denom > 0.0, denom, 1.0)
        t = np.clip(t, 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)  # (..., N, S)
        # Even-odd rule per polygon with a +x ray.
        y = p[..., 1]
        x = p[..., 0]
        y0, y1 = a[..., 1], b[..., 1]
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = a[..., 0] + (y - y0) * (b[..., 0] - a[..., 0]) / (y1 - y0)
        hits = (crosses & (x < x_at)).astype(np.int64)  # (..., N, S)
        onehot = (
            self.segment_polygon[..., :, None] == np.arange(self.polygon_count)
        ).astype(np.int64)  # (..., S, P)
        counts = hits @ onehot  # (..., N, P) crossings per polygon
        inside = np.any(counts % 2 == 1, axis=-1)
        out: FloatArray = np.where(inside, 0.0, d.min(axis=-1))
        return out


# Beyond this many (position, polygon edge) pairs per field, ObstacleField.collides
# searches near polygons only (a 1,000-drone episode has ~3,200 edges: 3.2 M pairs a frame).
DENSE_SEGMENT_PAIRS = 20_000


def _near_polygon_hits(xy: FloatArray, segments: FloatArray, polygon: NDArray[np.int64], cd: float
                       ) -> BoolArray:
    """(N,) inside a polygon (if ``cd`` > 0) or closer than ``cd`` to one of its edges.

    ``_polygon_distance`` restricted to the polygons whose bounding circle (about the
    mean of their vertices, through the farthest) lies within ``cd`` of the position:
    any other is farther than ``cd`` and does not contain it. Each edge's distance and
    ray crossing are computed by the same expressions, so the verdicts are the same.
    """
    from scipy.spatial import cKDTree

    n = xy.shape[0]
    hit = np.zeros(n, np.bool_)
    real = np.flatnonzero(segments[:, 0, 0] != _FAR)  # padding: single far points
    if real.size == 0 or n == 0:
        return hit
    a_all, b_all, pid = segments[real, 0, :], segments[real, 1, :], polygon[real]
    starts = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]])  # each polygon's edges are contiguous
    count = np.diff(np.r_[starts, pid.size])
    centre = np.add.reduceat(a_all, starts, axis=0) / count[:, None]
    owner = np.repeat(np.arange(starts.size), count)
    radius = np.maximum.reduceat(np.linalg.norm(a_all - centre[owner], axis=1), starts)
    reach = (radius + max(cd, 0.0)) * (1.0 + 1e-9) + 1e-9
    finite = np.flatnonzero(np.isfinite(xy).all(axis=1))
    if finite.size == 0:
        return hit
    found = cKDTree(centre).sparse_distance_matrix(cKDTree(xy[finite]), float(reach.max()),
                                                   output_type="ndarray")
    near = found["v"] < reach[found["i"]]
    poly_of, drone_of = found["i"][near].astype(np.intp), finite[found["j"][near].astype(np.intp)]
    if poly_of.size == 0:
        return hit
    # Every (pair, edge of the pair's polygon): the edge's distance and its ray crossing.
    per = count[poly_of]
    first = np.zeros(per.size, np.intp)
    np.cumsum(per[:-1], out=first[1:])
    edge = np.repeat(starts[poly_of] - first, per) + np.arange(int(per.sum()))
    p = xy[np.repeat(drone_of, per)]
    a, b = a_all[edge], b_all[edge]
    ab = b - a
    denom = np.sum(ab * ab, axis=-1)
    t = np.sum((p - a) * ab, axis=-1) / np.where(denom > 0.0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
    y, x = p[..., 1], p[..., 0]
    y0, y1 = a[..., 1], b[..., 1]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[..., 0] + (y - y0) * (b[..., 0] - a[..., 0]) / (y1 - y0)
    odd = np.add.reduceat((crosses & (x < x_at)).astype(np.int64), first) % 2 == 1
    close = np.minimum.reduceat(d, first) < cd
    hit[drone_of[close | (odd & (cd > 0.0))]] = True
    return hit


def _min_point_distance(xy: FloatArray, points: FloatArray) -> FloatArray:
    if points.shape[-2] == 0:
        return np.full(xy.shape[:-1], np.inf)
    diff = xy[..., :, None, :] - points[..., None, :, :]
    d2 = np.einsum("...nkd,...nkd->...nk", diff, diff)
    out: FloatArray = np.sqrt(d2.min(axis=-1))
    return out


def column_distance(field: ObstacleField, positions: ArrayLike, height: float | None) -> FloatArray:
    """3-D distance from each position (..., N, 3) to the nearest obstacle column; (..., N).

    Every shape of ``field`` is a solid vertical column over its footprint from the
    ground to ``height`` (None: unbounded). Below its top the distance is the
    horizontal one (``field.distance``); above it, sqrt(horizontal^2 + (z - height)^2)
    (the distance to the top face or its rim). With ``collide_with="points"`` the
    columns are vertical lines through the sampled points.
    """
    pos = np.asarray(positions, dtype=np.float64)
    flat = field.distance(pos)
    if height is None:
        return flat
    above = np.maximum(pos[..., 2] - height, 0.0)
    out: FloatArray = np.where(above > 0.0, np.sqrt(flat * flat + above * above), flat)
    return out


def column_collisions(
    field: ObstacleField, positions: ArrayLike, collision_distance: float, height: float | None
) -> BoolArray:
    """True where a position (..., N, 3) is closer than ``collision_distance`` to a column.

    The verdict of ``column_distance(...) < collision_distance``: below the tops it is
    ``field.collides`` on the horizontal plane, bit for bit.
    """
    pos = np.asarray(positions, dtype=np.float64)
    hit = field.collides(pos, collision_distance)
    if height is None:
        return hit
    above = pos[..., 2] > height
    if not above.any():
        return hit
    d = column_distance(field, pos, height)
    out: BoolArray = np.where(above, d < collision_distance, hit)
    return out


def column_points(points: ArrayLike, height: float, spacing: float) -> FloatArray:
    """The avoidance points of columns over 2-D outline points (K, 2): (K x L, 3).

    The outline repeated in L = ceil(height / spacing) + 1 evenly spaced layers from the
    ground (z = 0) to the top (z = ``height``), layer after layer.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    layers = int(np.ceil(height / spacing)) + 1 if height > 0.0 else 1
    z = np.linspace(0.0, height, layers)
    out: FloatArray = np.concatenate(
        [np.column_stack([pts, np.full(pts.shape[0], h)]) for h in z]
    ) if pts.size else np.zeros((0, 3))
    return out


def drone_collisions(
    positions: ArrayLike, active: ArrayLike | None, collision_distance: float, dims: int = 2
) -> BoolArray:
    """(..., N) True for every active vehicle closer than the distance to another active one.

    Both vehicles of a colliding pair are flagged (the paper counts such a crash as 2).
    Distances are horizontal (x, y), or with ``dims=3`` in 3-D (x, y, z).
    """
    xy = np.asarray(positions, dtype=np.float64)[..., :dims]
    n = xy.shape[-2]
    act = np.ones(xy.shape[:-1], dtype=bool) if active is None else np.asarray(active, bool)
    if n > DENSE_MAX_DRONES:
        return _drone_collisions_near(xy, np.broadcast_to(act, xy.shape[:-1]), collision_distance)
    diff = xy[..., :, None, :] - xy[..., None, :, :]
    d2 = np.einsum("...ijd,...ijd->...ij", diff, diff)
    close = d2 < collision_distance**2
    close &= act[..., :, None] & act[..., None, :]
    close &= ~np.eye(n, dtype=bool)
    hit: BoolArray = close.any(axis=-1)
    return hit


# Above this many vehicles per episode drone_collisions takes its pairs from a k-d tree.
DENSE_MAX_DRONES = 128


def _drone_collisions_near(xy: FloatArray, act: BoolArray, cd: float) -> BoolArray:
    """drone_collisions for many vehicles: candidate pairs from a k-d tree (a little wider
    than ``cd``), each judged by the dense path's own arithmetic, so the verdicts agree."""
    from scipy.spatial import cKDTree

    flat, fa = xy.reshape(-1, *xy.shape[-2:]), act.reshape(-1, act.shape[-1])
    hit = np.zeros(fa.shape, np.bool_)
    if not cd > 0.0:
        return hit.reshape(act.shape)
    for row in range(flat.shape[0]):
        live = np.flatnonzero(fa[row] & np.isfinite(flat[row]).all(axis=-1))
        if live.size < 2:
            continue
        pts = flat[row][live]
        pairs = cKDTree(pts).query_pairs(cd * (1.0 + 1e-9) + 1e-12, output_type="ndarray")
        if pairs.size == 0:
            continue
        diff = pts[pairs[:, 0]] - pts[pairs[:, 1]]
        close = np.einsum("pd,pd->p", diff, diff) < cd**2
        hit[row, live[pairs[close].reshape(-1)]] = True
    return hit.reshape(act.shape)


def arrivals(
    positions: ArrayLike, active: ArrayLike | None, target: ArrayLike, radius: float, dims: int = 2
) -> BoolArray:
    """(..., N) True for active vehicles within ``radius`` of the target (..., 2 or D):
    horizontal distance, or with ``dims=3`` the 3-D one (a target (x, y, z))."""
    xy = np.asarray(positions, dtype=np.float64)[..., :dims]
    tgt = np.asarray(target, dtype=np.float64)[..., :dims]
    d = np.linalg.norm(xy - tgt[..., None, :], axis=-1)
    hit: BoolArray = d < radius
    if active is not None:
        hit &= np.asarray(active, dtype=bool)
    return hit


@dataclass(frozen=True)
class WorldEdges:
    """What happens at the world's border ``[0, width] x [0, height]``.

    ``wrap``: positions wrap around (as in the paper: distances ignore the wrap);
    ``walls``: positions are clamped and the outward velocity component removed;
    ``open``: nothing happens.

    ``ceiling``: a 3-D world's height. With ``wrap`` or ``walls`` the altitude (third
    axis) is then clamped to ``[0, ceiling]`` (the ground and the ceiling are walls, a
    sky does not wrap) and the outward vertical velocity removed; None: z is free.
    """

    mode: EdgeMode = "open"
    size: tuple[float, float] = PAPER_WORLD_SIZE
    ceiling: float | None = None

    def apply(
        self, position: FloatArray, velocity: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        if self.mode == "open":
            return position, velocity
        size = np.asarray(self.size, dtype=np.float64)
        pos = position.copy()
        vel = velocity.copy()
        xy = pos[..., :2]
        if self.ceiling is not None and pos.shape[-1] > 2:
            z, vz = pos[..., 2], vel[..., 2]
            vel[..., 2] = np.where(((z < 0.0) & (vz < 0.0)) | ((z > self.ceiling) & (vz > 0.0)), 0.0, vz)
            pos[..., 2] = np.clip(z, 0.0, self.ceiling)
        if self.mode == "wrap":
            pos[..., :2] = np.mod(xy, size)
            return pos, vel
        low = xy < 0.0
        high = xy > size
        pos[..., :2] = np.clip(xy, 0.0, size)
        vxy = vel[..., :2]
        vel[..., :2] = np.where((low & (vxy < 0.0)) | (high & (vxy > 0.0)), 0.0, vxy)
        return pos, vel


def paper_walls(step: float = 5.0) -> PointSet:
    """The two point walls by the target corner: x = 1200, y in [525, 700); y = 700, x in [900, 1200)."""
    ys = np.arange(525.0, 700.0, step)
    xs = np.arange(900.0, 1200.0, step)
    wall_x = np.stack([np.full_like(ys, 1200.0), ys], axis=-1)
    wall_y = np.stack([xs, np.full_like(xs, 700.0)], axis=-1)
    return PointSet(np.concatenate([wall_x, wall_y]))


def paper_layout(
    rng: np.random.Generator,
    count: int = 8,
    left_x: tuple[int, int] = (200, 950),
    left_y: tuple[int, int] = (200, 450),
    walls: bool = True,
) -> ObstacleField:
    """The paper's random layout: ``count`` diamonds with integer left vertex, plus walls.

    Collisions use the sampled points only (36 per diamond, 95 wall points), as the
    authors' program did; with the defaults the field has 383 points.
    """
    w = rng.integers(left_x[0], left_x[1] + 1, size=count)
    h = rng.integers(left_y[0], left_y[1] + 1, size=count)
    diamonds = [Diamond((float(a), float(b)), 25.0) for a, b in zip(w, h, strict=True)]
    shapes: list[Shape] = list(diamonds)
    pts = [d.paper_points() for d in diamonds]
    if walls:
        wall = paper_walls()
        shapes.append(wall)
        pts.append(wall.points)
    points = np.concatenate(pts) if pts else np.zeros((0, 2))
    return ObstacleField.from_shapes(shapes, collide_with="points", points=points)


def random_starts(
    rng: np.random.Generator,
    count: int,
    region: tuple[float, float, float, float] = PAPER_START_REGION,
) -> FloatArray:
    """``count`` positions uniform in the box (min_x, min_y, max_x, max_y); (count, 2)."""
    x0, y0, x1, y1 = region
    xs = rng.uniform(x0, x1, size=count)
    ys = rng.uniform(y0, y1, size=count)
    return np.stack([xs, ys], axis=-1)
