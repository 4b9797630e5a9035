"""Neighbour search: which vehicle pairs and vehicle-obstacle pairs are within range.

Both searches return the same thing, a flat list of directed edges over the
flattened batch (vehicle ``i`` sees object ``j`` at offset ``q_j - p_i``), sorted
by ``i``, so the rules are written once over edges. ``dense`` builds the full
distance array (fast for small N and for many small episodes in one batch);
``tree`` uses scipy's cKDTree per episode (fast for large N). They give the same
edges; only floating-point summation order can differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = [
    "DENSE_MAX_N",
    "DENSE_MAX_OBSTACLE_PAIRS",
    "Edges",
    "SearchMethod",
    "obstacle_edges",
    "resolve_method",
    "vehicle_edges",
]

SearchMethod = Literal["auto", "dense", "tree"]

# Above this many vehicles per episode the tree wins (bench/bench_flocking.py measures it).
DENSE_MAX_N = 48
# Above this many vehicle-obstacle pairs per episode the obstacle tree wins.
DENSE_MAX_OBSTACLE_PAIRS = 200_000

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class Edges:
    """Directed edges i -> j with offset q_j - p_i and distance, sorted by i.

    ``i`` indexes flattened vehicles (episode * N + vehicle); ``j`` indexes the
    flattened objects seen (vehicles for vehicle edges, obstacle rows for obstacle
    edges, again flattened over the batch).

    ``distance`` is the square root of the summed squares, so for offsets below about
    1e-154 it is computed from a subnormal or zero square: right for the range tests,
    wrong to divide by (the law counts such points as coincident, ``law._direction``).
    """

    i: IntArray
    j: IntArray
    offset: FloatArray  # (E, D)
    distance: FloatArray  # (E,)

    def where(self, keep: NDArray[np.bool_]) -> Edges:
        return Edges(self.i[keep], self.j[keep], self.offset[keep], self.distance[keep])


def resolve_method(method: SearchMethod, n: int) -> Literal["dense", "tree"]:
    if method == "auto":
        return "dense" if n <= DENSE_MAX_N else "tree"
    return method


def _empty(d: int) -> Edges:
    return Edges(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, d)), np.zeros(0))


def vehicle_edges(
    positions: FloatArray,
    active: NDArray[np.bool_],
    radius: float,
    method: Literal["dense", "tree"],
    observers: NDArray[np.bool_] | None = None,
) -> Edges:
    """Edges between distinct active vehicles closer than ``radius`` (strict).

    ``positions`` is (B, N, D), ``active`` (B, N). ``observers`` (B, N), a subset of
    ``active``, limits the edges to those *from* these vehicles (default: all active):
    evaluating one drone of each episode costs one row, not the whole distance array.
    """
    b, n, d = positions.shape
    if n < 2:
        return _empty(d)
    obs = active if observers is None else observers
    if method == "dense":
        rb, ri = np.nonzero(obs)  # one row per observing vehicle, in flat order
        offset = positions[rb] - positions[rb, ri][:, None, :]  # [row, j] = p_j - p_i
        dist2 = np.einsum("rjd,rjd->rj", offset, offset)
        mask = (dist2 < radius * radius) & active[rb]
        mask[np.arange(rb.size), ri] = False  # not one's own neighbour
        er, ej = np.nonzero(mask)
        eb = rb[er]
        return Edges(eb * n + ri[er], eb * n + ej, offset[er, ej], np.sqrt(dist2[er, ej]))
    parts_i: list[IntArray] = []
    parts_j: list[IntArray] = []
    for e in range(b):
        idx = np.flatnonzero(active[e])
        if idx.size < 2:
            continue
        pts = positions[e, idx]
        pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
        if pairs.size == 0:
            continue
        a, c = idx[pairs[:, 0]] + e * n, idx[pairs[:, 1]] + e * n
        parts_i += [a, c]
        parts_j += [c, a]
    if not parts_i:
        return _empty(d)
    ii = np.concatenate(parts_i)
    jj = np.concatenate(parts_j)
    if observers is not None:
        seen_by = observers.reshape(-1)[ii]
        ii, jj = ii[seen_by], jj[seen_by]
    order = np.lexsort((jj, ii))
    ii, jj = ii[order], jj[order]
    flat = positions.reshape(-1, d)
    offset = flat[jj] - flat[ii]
    dist2 = np.einsum("ed,ed->e", offset, offset)
    keep = dist2 < radius * radius  # query_pairs includes the boundary; the law is strict
    return Edges(ii[keep], jj[keep], offset[keep], np.sqrt(dist2[keep]))


def obstacle_edges(
    positions: FloatArray,
    active: NDArray[np.bool_],
    obstacles: FloatArray,
    radius: float,
    method: Literal["dense", "tree"],
    observers: NDArray[np.bool_] | None = None,
) -> Edges:
    """Edges from active vehicles (or just ``observers``) to obstacle points closer than ``radius``.

    ``obstacles`` is (B, K, D) or (1, K, D) shared by all episodes; rows with NaN are
    ignored (that is how ragged batches pad). ``j`` indexes the flattened (B or 1, K) rows.
    The range test is strict.
    """
    b, n, d = positions.shape
    bo, k, _ = obstacles.shape
    if k == 0:
        return _empty(d)
    obs = active if observers is None else observers
    if method == "dense":
        rb, ri = np.nonzero(obs)
        offset = obstacles[rb if bo > 1 else np.zeros_like(rb)] - positions[rb, ri][:, None, :]  # (R, K, D)
        # Squared distances first: the square root is taken only on the few edges kept.
        dist2 = np.einsum("rkd,rkd->rk", offset, offset)
        with np.errstate(invalid="ignore"):
            mask = dist2 < radius * radius
        er, ek = np.nonzero(mask)
        eb = rb[er]
        jb = eb if bo > 1 else np.zeros_like(eb)
        return Edges(eb * n + ri[er], jb * k + ek, offset[er, ek], np.sqrt(dist2[er, ek]))
    parts_i: list[IntArray] = []
    parts_j: list[IntArray] = []
    shared_tree = None
    for e in range(b):
        ob = obstacles[e if bo > 1 else 0]
        valid = np.flatnonzero(np.isfinite(ob).all(axis=1))
        idx = np.flatnonzero(obs[e])
        if valid.size == 0 or idx.size == 0:
            continue
        if bo > 1 or shared_tree is None:
            tree = cKDTree(ob[valid])
            if bo == 1:
                shared_tree = tree
        else:
            tree = shared_tree
        hits = tree.query_ball_point(positions[e, idx], radius, return_sorted=True)
        counts = np.fromiter((len(h) for h in hits), dtype=np.intp, count=len(hits))
        if counts.sum() == 0:
            continue
        parts_i.append(np.repeat(idx + e * n, counts))
        parts_j.append(valid[np.concatenate([np.asarray(h, dtype=np.intp) for h in hits])]
                       + (e * k if bo > 1 else 0))
    if not parts_i:
        return _empty(d)
    ii = np.concatenate(parts_i)
    jj = np.concatenate(parts_j)
    flat_o = obstacles.reshape(-1, d)
    offset = flat_o[jj] - positions.reshape(-1, d)[ii]
    dist2 = np.einsum("ed,ed->e", offset, offset)
    keep = dist2 < radius * radius
    return Edges(ii[keep], jj[keep], offset[keep], np.sqrt(dist2[keep]))
