"""The separation guard: the last filter between the flocking law and the velocity setpoints.

It owns one question: given where every vehicle is (predicted, with an uncertainty),
how fast it moves, how hard it can brake and how late its next command will act,
which change to the law's commands keeps every pair of vehicles, and every vehicle
and known obstacle point, at least ``min_separation_m`` apart? Pure numpy: no I/O,
no clock; the caller supplies the delay and the uncertainties (docs/safety.md).

Approach: a braking-distance safety barrier filtered per vehicle, after Wang, Ames and
Egerstedt, "Safety barrier certificates for collision-free multirobot systems", IEEE
Transactions on Robotics 33(3), 2017: with bounded deceleration the speed at which a
vehicle closes on something must stay below what braking can cancel in the gap left,
and a pair's constraint is split between its two vehicles. Here the barrier is inflated
by the command delay ``tau`` (latency + a control period + the autopilot's response)
and by the position uncertainties, and split conservatively: each vehicle keeps its own
speed towards a neighbour low enough to stop within *its half* of the gap whatever the
neighbour does, plus the distance a neighbour moving away cannot help covering before
it stops (the safe following distance of Shalev-Shwartz, Shammah and Shashua, "On a
formal model of safe and scalable self-driving cars", arXiv:1708.06374, 2017); an
obstacle point (a vehicle that never moves) leaves it the whole gap. For each directed
edge (vehicle i, neighbour or obstacle point j), ``n`` the unit vector from i to j:

- the gap: ``g = (d - D - u_i - u_j) / 2 + r_j^2 / (2 a)`` to a guarded vehicle
  (``r_j`` its speed away from i), ``d - D - u_i`` to an obstacle point, ``d - D - u_i -
  u_j`` to an unguarded vehicle (``active=False``), a moving obstacle whose velocity is
  taken as constant: that constraint holds in its frame;
- the limit on i's command towards j, ``c . n <= b``: the largest ``c_n`` with
  ``max(S, c_n) tau + c_n M / (2 a_b) <= g``. For ``tau`` the vehicle still follows
  commands already sent, at up to ``S`` towards j (its speed now, more if it is still
  accelerating towards earlier, larger limits, never ``a tau`` more); then it stops
  straight (the velocity loop has one acceleration limit for all axes, so from velocity
  w a stop covers ``w_n |w| / 2a`` along n, not ``w_n^2 / 2a``), from a speed of at most
  ``M``, its speed cap or its speed now. Leave out the pipeline and a vehicle that is
  accelerating, or braking at a long delay, overshoots the margin (by 1.5 m at 1 s in a
  delayed 1-D simulation);
- braking first: while a vehicle has to brake along some edges (its command or its
  velocity exceeds their limits), the turn asked of it is cut to the braking change
  itself, so that at least ``1/sqrt(2)`` of a shared acceleration limit brakes; the
  barrier plans with ``a_b = a / sqrt(2)`` accordingly. Without it the law can spend
  the whole acceleration limit on a turn while the vehicle closes on an obstacle;
- a speed cap ``V(g_near)``, the closed form of :func:`latency_speed_limit` (``v tau +
  v^2 / (2 a_b) = g``), from the full gap to the nearest neighbour or obstacle: stopping
  distance plus speed x delay must fit in the margin, so the flock slows as the delay
  grows and holds at very long delays (or uncertainties as large as the spacing) rather
  than flies blind. Two vehicles already inside the margin hold: they are the
  supervisor's separation-breach failsafe's business;
- per vehicle, the command is replaced by its exact projection on its half-spaces
  (the nearest admissible point among the command and its projections on the faces
  spanned by one, two or three of the constraints, over each vehicle's tightest
  ``PROJECTION_EDGES``, ties kept together so the result does not depend on the order
  of vehicles, edges or obstacle rows), then scaled towards zero until the speed cap
  and every limit ``b >= 0`` hold. Zero satisfies all of those, so the command returned
  never exceeds a limit towards a guarded vehicle or an obstacle point; only an
  unguarded vehicle driving at a guarded one gives a negative limit (get out of the
  way), met as far as the rest allows;
- hysteresis (``hysteresis_m``), with a :class:`GuardState` carried across ticks: an
  edge, or a vehicle's speed cap, that bound on the last tick is computed with its gap
  reduced by ``hysteresis_m`` and releases only once the command fits the reduced gap,
  so a pair held at the margin does not toggle brake/go each tick.

Each vehicle's edges are searched within its own radius, beyond which no limit can
bind its command or velocity and no gap is its nearest (sized from the nearest
distances first): the dense distance array for up to ``DENSE_MAX_N`` vehicles and for
batches, a cKDTree per episode above. Far from everything the law's command comes
back bit for bit.

The guarantee holds for the model the tests fly: positions within ``uncertainty_m`` of
the given ones, velocities as given, a velocity loop that accelerates and brakes with
at most ``max_decel_m_s2`` in total, each command acting ``delay_s`` after it is sent,
the guard in the loop every tick, and a start that is safe itself (the guard cannot
take back momentum it was never asked to limit). It is conservative by construction:
a flock on a 6 m lattice with 2 m separation, 0.3 m uncertainty and a 0.15 s delay is
held to about 3.5 m/s (1.3 m/s at a 1 s delay). Unguarded vehicles are evaded best
effort: one that drives into a guarded vehicle boxed in by others can reach it.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from swarmctl.errors import ParamsError

__all__ = [
    "DENSE_MAX_N",
    "GuardParams",
    "GuardResult",
    "GuardState",
    "guard",
    "latency_speed_limit",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

# Up to this many vehicles per episode (and for every batch) pairs come from the dense
# distance array; above it, from a cKDTree per episode (bench/bench_guard.py).
DENSE_MAX_N = 48
# A batch of episodes uses the dense distance array up to this many entries in all.
DENSE_MAX_BATCH_PAIRS = 4_000_000
# Vehicle x obstacle-point distances computed densely up to this many; above, by trees.
DENSE_MAX_OBSTACLE_PAIRS = 100_000
# The projection is exact over this many of each vehicle's tightest constraints (more
# when constraints tie for the last place, up to PROJECTION_EDGES_TIED).
PROJECTION_EDGES = 5
PROJECTION_EDGES_TIED = 10
# While braking, the turn asked for is cut to this times the braking change, so at least
# 1/sqrt(1 + TURN_RATIO^2) of a shared acceleration limit brakes; the barrier plans with
# that share of max_decel_m_s2.
TURN_RATIO = 1.0
BRAKE_SHARE = 1.0 / math.sqrt(1.0 + TURN_RATIO**2)
# Violations below this after the projection are rounding, not worth the final scaling.
_RESIDUAL_M_S = 1e-9
# Gaps below this count as none (their squares underflow in the closed form).
_TINY_GAP_M = 1e-12
# A bound no command reaches (padding in the projection).
_FAR_M_S = 1e12
# Relative slack on the relevance radius, so float rounding at the boundary never drops
# an edge that could bind.
_RADIUS_SLACK = 1.0 + 1e-9


@dataclass(frozen=True)
class GuardParams:
    """What the guard assumes. Lengths in metres, speeds in m/s, time in seconds."""

    min_separation_m: float          # no pair (or vehicle-obstacle) closer than this
    max_decel_m_s2: float = 3.0      # what each vehicle can brake with
    delay_s: float = 0.15            # command delay (latency + a period + response)
    max_speed_m_s: float = 5.0
    hysteresis_m: float = 0.5        # release margin against chattering

    def __post_init__(self) -> None:
        checks = {
            "min_separation_m": (self.min_separation_m, 0.0, False),
            "max_decel_m_s2": (self.max_decel_m_s2, 0.0, True),
            "delay_s": (self.delay_s, 0.0, False),
            "max_speed_m_s": (self.max_speed_m_s, 0.0, True),
            "hysteresis_m": (self.hysteresis_m, 0.0, False),
        }
        for name, (value, low, strict) in checks.items():
            if not math.isfinite(value) or value < low or (strict and value == low):
                bound = f"> {low:g}" if strict else f">= {low:g}"
                raise ParamsError(f"GuardParams.{name} must be finite and {bound}, got {value!r}")


@dataclass
class GuardResult:
    """One call's output; leading axes as the input's.

    ``speed_limit_m_s`` is the tightest limit the guard applied: the speed cap, or the
    limit towards a neighbour or obstacle point (0 when it may not approach at all), of
    those that could bind this command or this velocity; ``max_speed_m_s`` when none,
    and for inactive vehicles.
    """

    velocity: FloatArray          # (..., N, D) the guarded command
    intervened: BoolArray         # (..., N) this call changed the vehicle's command
    speed_limit_m_s: FloatArray   # (..., N) the cap it applied (max_speed when none)


class GuardState:
    """What the guard remembers between ticks: hysteresis flags, counts, and what it sent.

    Flags are kept per directed edge (vehicle, neighbour or obstacle row) and per
    vehicle (its speed cap), keyed by index: keep the order of vehicles and obstacle
    rows stable from one call to the next. A call with a different shape (batch,
    N, D or the number of obstacle rows) starts afresh.

    ``period_s``, the interval between calls, lets the state keep the commands it
    returned over the last ``delay_s``: the commands still in the pipeline. The guard
    then knows how fast they can take each vehicle towards each neighbour before a new
    command acts, instead of assuming the worst (accelerating at ``max_decel_m_s2`` for
    the whole delay), which at long delays holds a flock that could fly. Only give it if
    every command the guard returns is what is sent, at that period.
    """

    def __init__(self, period_s: float | None = None) -> None:
        if period_s is not None and not (math.isfinite(period_s) and period_s > 0.0):
            raise ParamsError(f"GuardState.period_s must be finite and > 0, got {period_s!r}")
        self.period_s = period_s
        self.reset()

    def reset(self) -> None:
        """Forget the flags, the counts and the commands sent."""
        self._shape: tuple[int, ...] | None = None
        self._engaged: NDArray[np.int64] = np.zeros(0, np.int64)  # sorted edge keys
        self._capped: BoolArray = np.zeros(0, np.bool_)
        self._count: NDArray[np.int64] = np.zeros(0, np.int64)
        self._lead: tuple[int, ...] = ()
        self._sent: list[FloatArray] = []  # flat (B * N, D) commands, oldest first

    @property
    def interventions(self) -> NDArray[np.int64]:
        """Per vehicle, the number of calls that changed its command, shape (..., N)."""
        return self._count.reshape(self._lead) if self._shape is not None else self._count.copy()

    @property
    def engaged_edges(self) -> int:
        """How many (vehicle, neighbour or obstacle) constraints bound on the last call."""
        return int(self._engaged.size)

    def _prepare(self, shape: tuple[int, ...], lead: tuple[int, ...], flat_n: int) -> None:
        if self._shape != shape:
            self.reset()
            self._shape = shape
            self._lead = lead
            self._capped = np.zeros(flat_n, np.bool_)
            self._count = np.zeros(flat_n, np.int64)

    def _window(self, delay_s: float) -> int:
        """How many past commands can still act within ``delay_s`` (0: unknown)."""
        if self.period_s is None:
            return 0
        return math.ceil(delay_s / self.period_s - 1e-9) + 1

    def _pipeline(self, delay_s: float) -> FloatArray | None:
        """The commands in the pipeline, (W, B * N, D), or None before the state has them all."""
        w = self._window(delay_s)
        if w == 0 or len(self._sent) < w:
            return None
        return np.stack(self._sent[-w:])

    def _record(self, sent: FloatArray, delay_s: float) -> None:
        w = self._window(delay_s)
        if w:
            self._sent.append(sent)
            del self._sent[:-w]


@overload
def latency_speed_limit(gap_m: float, delay_s: float, max_decel_m_s2: float) -> float: ...
@overload
def latency_speed_limit(
    gap_m: ArrayLike, delay_s: ArrayLike, max_decel_m_s2: ArrayLike) -> float | FloatArray: ...
def latency_speed_limit(
    gap_m: ArrayLike, delay_s: ArrayLike, max_decel_m_s2: ArrayLike) -> float | FloatArray:
    """The speed v whose stopping distance with delay fills the gap: ``v tau + v^2 / (2 a) = gap``.

    ``v = a (-tau + sqrt(tau^2 + 2 gap / a))``, computed as ``2 gap / (tau + sqrt(tau^2 + 2 gap / a))``
    so it stays accurate when ``tau^2 >> gap / a``. 0 for ``gap <= 0`` (and below a picometre,
    where the squares underflow). Broadcasts; a float when every argument is a scalar.
    """
    g = np.asarray(gap_m, dtype=np.float64)
    g = np.where(g > _TINY_GAP_M, g, 0.0)
    tau = np.asarray(delay_s, dtype=np.float64)
    a = np.asarray(max_decel_m_s2, dtype=np.float64)
    den = tau + np.sqrt(tau * tau + 2.0 * g / a)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(den > 0.0, 2.0 * g / den, 0.0)
    if v.ndim == 0:
        return float(v)
    return v


def _speed_limit(gap: FloatArray, tau: float, a: float) -> FloatArray:
    g = np.where(gap > _TINY_GAP_M, gap, 0.0)
    den = tau + np.sqrt(tau * tau + (2.0 / a) * g)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0.0, 2.0 * g / np.where(den > 0.0, den, 1.0), 0.0)


def _edge_limit(gap: FloatArray, v0: FloatArray, s_past: FloatArray, speed: FloatArray,
                tau: float, a: float, a_max: float, sent: FloatArray | None = None) -> FloatArray:
    """Largest commanded speed along an edge that can still be stopped within ``gap``.

    ``v0`` is the current speed along the edge (towards the object, in the object's
    frame), ``s_past`` a bound on the speed at which the gap closed over the last
    ``tau`` (how much larger it was when the commands now in the pipeline were chosen),
    ``speed`` a bound on the vehicle's whole speed (in that frame) now and as commanded,
    ``a`` the deceleration planned with, ``a_max`` the most the vehicle can accelerate,
    ``sent`` (when known) the fastest of the commands in the pipeline along the edge.

    Braking is a straight stop with the acceleration limit shared by every axis: from
    velocity w it covers ``w_n |w| / (2 a)`` along the edge, not ``w_n^2 / (2 a)``, which
    would need all of the deceleration along the edge. So a command c is admissible when
    ``max(S, c_n) tau + c_n M / (2 a) <= gap``: the pipeline moves the vehicle at up to S
    along the edge for tau, then it stops straight from a speed of at most M.
    """
    m = np.maximum(speed, 1e-9)
    g = np.maximum(gap, 0.0)
    # Commands in the pipeline were limited by V(gap then) <= sqrt(2 a gap then).
    pipeline = np.sqrt((2.0 * a) * np.maximum(gap + tau * s_past, 0.0))
    s = np.minimum(np.maximum(v0, pipeline), v0 + a_max * tau)
    if sent is not None:
        # The velocity stays between the current one and the commands it is steered to.
        s = np.minimum(s, np.maximum(v0, sent))
    s = np.maximum(s, 0.0)
    steady = g / (tau + m / (2.0 * a))
    brake = (2.0 * a) * np.maximum(gap - s * tau, 0.0) / m
    return np.minimum(steady, brake)


@dataclass
class _Edges:
    src: IntArray      # flat vehicle index (episode * N + i), non-decreasing
    obj: IntArray      # object in the episode: vehicle j < N, or N + obstacle row
    offset: FloatArray  # (E, D) object - vehicle
    dist: FloatArray    # (E,)


def _empty_edges(d: int) -> _Edges:
    return _Edges(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, d)), np.zeros(0))


class _Search:
    """The neighbourhoods of one call: first each vehicle's nearest distances, then its edges.

    Vehicle pairs come from the dense distance array for small N and for batches, from a
    cKDTree per episode for one large episode; obstacle points from a dense array up to
    ``DENSE_MAX_OBSTACLE_PAIRS`` distances, else from trees. ``nearest_vehicle`` and
    ``nearest_obstacle`` (flat, inf when none) let the caller size each vehicle's search
    radius before any edge is built: the edge count, not the search, is what costs.
    """

    def __init__(self, pos: FloatArray, active: BoolArray, obstacles: FloatArray, rows: IntArray) -> None:
        b, n, d = pos.shape
        self.pos, self.active, self.obstacles, self.rows = pos, active, obstacles, rows
        self.flat = pos.reshape(-1, d)
        self.nearest_vehicle = np.full(b * n, np.inf)
        self.nearest_obstacle = np.full(b * n, np.inf)
        self._dense = n <= DENSE_MAX_N or (b > 1 and b * n * n <= DENSE_MAX_BATCH_PAIRS)
        self._trees: list[cKDTree | None] = []
        if n >= 2 and self._dense:
            off = pos[:, None, :, :] - pos[:, :, None, :]  # [e, i, j] = p_j - p_i
            dist2 = np.einsum("eijd,eijd->eij", off, off)
            idx = np.arange(n)
            dist2[:, idx, idx] = np.inf
            self._off, self._dist2 = off, dist2
            self.nearest_vehicle = np.sqrt(dist2.min(axis=2)).reshape(-1)
        elif n >= 2:
            for e in range(b):
                if not active[e].any():
                    self._trees.append(None)
                    continue
                tree = cKDTree(pos[e])
                self._trees.append(tree)
                self.nearest_vehicle[e * n:(e + 1) * n] = tree.query(pos[e], k=2)[0][:, 1]
        self.sources = np.flatnonzero(active.reshape(-1))
        k = obstacles.shape[0]
        self._obs_dense = self.sources.size * k <= DENSE_MAX_OBSTACLE_PAIRS
        if k and self.sources.size:
            if self._obs_dense:
                self._off_o = obstacles[None, :, :] - self.flat[self.sources][:, None, :]
                self._dist2_o = np.einsum("skd,skd->sk", self._off_o, self._off_o)
                self.nearest_obstacle[self.sources] = np.sqrt(self._dist2_o.min(axis=1))
            else:
                self._tree_o = cKDTree(obstacles)
                self.nearest_obstacle[self.sources] = self._tree_o.query(self.flat[self.sources])[0]

    def vehicle_edges(self, radius: FloatArray) -> _Edges:
        """Edges from each active vehicle i to the vehicles closer than ``radius[i]`` (flat)."""
        b, n, d = self.pos.shape
        if n < 2 or not self.sources.size:
            return _empty_edges(d)
        if self._dense:
            r = radius.reshape(b, n)
            mask = (self._dist2 < (r * r)[:, :, None]) & self.active[:, :, None]
            eb, ei, ej = np.nonzero(mask)
            return _Edges(eb * n + ei, ej, self._off[eb, ei, ej], np.sqrt(self._dist2[eb, ei, ej]))
        parts: list[NDArray[np.int64]] = []
        dists: list[FloatArray] = []
        for e, tree in enumerate(self._trees):
            if tree is None:
                continue
            r = np.where(self.active[e], radius[e * n:(e + 1) * n], -1.0)
            pairs = tree.query_pairs(float(r.max()), output_type="ndarray")
            if pairs.size == 0:
                continue
            p, q = pairs[:, 0], pairs[:, 1]
            gap = self.pos[e, q] - self.pos[e, p]
            dist = np.sqrt(np.einsum("ed,ed->e", gap, gap))
            from_p, from_q = dist < r[p], dist < r[q]
            base = e * n
            parts += [(p[from_p] + base).astype(np.int64) * n + q[from_p],
                      (q[from_q] + base).astype(np.int64) * n + p[from_q]]
            dists += [dist[from_p], dist[from_q]]
        if not parts:
            return _empty_edges(d)
        key = np.concatenate(parts)
        order = np.argsort(key)  # by source, then object
        key = key[order]
        src, obj = (key // n).astype(np.intp), (key % n).astype(np.intp)
        off = self.flat[(src // n) * n + obj] - self.flat[src]
        return _Edges(src, obj, off, np.concatenate(dists)[order])

    def obstacle_edges(self, radius: FloatArray) -> _Edges:
        """Edges from each active vehicle i to the obstacle points closer than ``radius[i]``."""
        _, n, d = self.pos.shape
        k = self.obstacles.shape[0]
        if k == 0 or not self.sources.size:
            return _empty_edges(d)
        r = radius[self.sources]
        if self._obs_dense:
            es, ek = np.nonzero(self._dist2_o < (r * r)[:, None])
            return _Edges(self.sources[es], n + self.rows[ek], self._off_o[es, ek],
                          np.sqrt(self._dist2_o[es, ek]))
        hits = cKDTree(self.flat[self.sources]).sparse_distance_matrix(
            self._tree_o, float(r.max()), output_type="ndarray")
        if hits.size == 0:
            return _empty_edges(d)
        key = hits["i"].astype(np.intp) * k + hits["j"].astype(np.intp)
        key.sort()
        si, ki = key // k, key % k
        src = self.sources[si]
        off = self.obstacles[ki] - self.flat[src]
        dist = np.sqrt(np.einsum("ed,ed->e", off, off))
        keep = dist < r[si]
        return _Edges(src[keep], n + self.rows[ki[keep]], off[keep], dist[keep])


def _merge(a: _Edges, b: _Edges) -> _Edges:
    """One edge list sorted by source: each vehicle's neighbours, then its obstacle points."""
    if b.src.size == 0:
        return a
    if a.src.size == 0:
        return b
    # Both lists are sorted by source; slot b's edges after a's edges of the same source.
    at_b = np.searchsorted(a.src, b.src, side="right") + np.arange(b.src.size)
    total = a.src.size + b.src.size
    from_b = np.zeros(total, np.bool_)
    from_b[at_b] = True
    at_a = np.flatnonzero(~from_b)
    src = np.empty(total, np.intp)
    obj = np.empty(total, np.intp)
    dist = np.empty(total)
    off = np.empty((total, a.offset.shape[1]))
    for dest, part in ((at_a, a), (at_b, b)):
        src[dest] = part.src
        obj[dest] = part.obj
        dist[dest] = part.dist
        off[dest] = part.offset
    return _Edges(src, obj, off, dist)


def _as_points(name: str, value: ArrayLike) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-1] < 1:
        raise ValueError(f"{name} must have shape (..., N, D), got {arr.shape}")
    return arr


def guard(
    positions: ArrayLike,
    velocities: ArrayLike,
    commands: ArrayLike,
    params: GuardParams,
    *,
    uncertainty_m: ArrayLike | None = None,
    obstacles: ArrayLike | None = None,
    active: ArrayLike | None = None,
    state: GuardState | None = None,
) -> GuardResult:
    """Change the law's velocity commands as little as this filter can so no pair can collide.

    ``positions`` (predicted now), ``velocities`` (measured or predicted now) and
    ``commands`` (the law's output) are (..., N, D), D = 2 or 3, any leading batch
    axes (episodes stepped together; pairs never cross episodes). ``uncertainty_m``
    is (..., N) or a scalar (default 0): how far each vehicle may be from its given
    position. ``obstacles`` (K, D) are fixed points shared by every episode; rows with
    NaN are ignored. ``active`` (..., N), default all: inactive vehicles are moving
    obstacles (their velocity taken as constant), their commands come back as given.
    ``state`` carries the hysteresis flags, the intervention counts and (with its
    ``period_s``) the commands in the pipeline across ticks (None: stateless).
    Raises ValueError for inconsistent shapes or a negative uncertainty.
    """
    pos = _as_points("positions", positions)
    vel = _as_points("velocities", velocities)
    cmd = _as_points("commands", commands)
    if vel.shape != pos.shape or cmd.shape != pos.shape:
        raise ValueError(f"positions, velocities and commands must have one shape, got "
                         f"{pos.shape}, {vel.shape}, {cmd.shape}")
    lead = pos.shape[:-1]
    n, d = pos.shape[-2:]
    b = int(np.prod(pos.shape[:-2], dtype=np.int64))
    unc = (np.zeros(lead) if uncertainty_m is None
           else np.broadcast_to(np.asarray(uncertainty_m, dtype=np.float64), lead))
    if not np.all(np.isfinite(unc)) or np.any(unc < 0.0):
        raise ValueError("uncertainty_m must be finite and >= 0")
    act = (np.ones(lead, np.bool_) if active is None
           else np.broadcast_to(np.asarray(active, dtype=np.bool_), lead))
    if obstacles is None:
        obs_all = np.zeros((0, d))
    else:
        obs_all = np.asarray(obstacles, dtype=np.float64)
        if obs_all.size == 0:
            obs_all = np.zeros((0, d))
        if obs_all.ndim != 2 or obs_all.shape[1] != d:
            raise ValueError(f"obstacles must have shape (K, {d}), got {obs_all.shape}")
    rows = np.flatnonzero(np.isfinite(obs_all).all(axis=1))
    obs = obs_all[rows]
    k_all = obs_all.shape[0]

    P = pos.reshape(b, n, d)
    A = act.reshape(b, n)
    flat_n = b * n
    Pf = P.reshape(flat_n, d)
    Vf = vel.reshape(flat_n, d)
    Cf = cmd.reshape(flat_n, d)
    Uf = np.ascontiguousarray(unc, dtype=np.float64).reshape(flat_n)
    Af = A.reshape(flat_n)

    if state is not None:
        state._prepare((*pos.shape, k_all), lead, flat_n)
    capped_old = state._capped if state is not None else np.zeros(flat_n, np.bool_)

    out, intervened, limit, engaged_keys, capped_new = _guard_flat(
        P, Pf, Vf, Cf, Uf, A, Af, obs, rows, n, k_all, params,
        state._engaged if state is not None else None, capped_old,
        state._pipeline(params.delay_s) if state is not None else None)

    if state is not None:
        state._engaged = engaged_keys
        state._capped = capped_new
        state._count += intervened
        state._record(out, params.delay_s)
    return GuardResult(out.reshape(pos.shape), intervened.reshape(lead), limit.reshape(lead))


def _segments(src: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """For edges sorted by source: each segment's first edge, its vehicle, and each edge's segment."""
    new = np.empty(src.size, np.bool_)
    new[0] = True
    np.not_equal(src[1:], src[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    return starts, src[starts], np.cumsum(new) - 1


def _guard_flat(
    P: FloatArray, Pf: FloatArray, Vf: FloatArray, Cf: FloatArray, Uf: FloatArray,
    A: BoolArray, Af: BoolArray, obs: FloatArray, rows: IntArray, n: int, k_all: int,
    params: GuardParams, engaged_old: NDArray[np.int64] | None, capped_old: BoolArray,
    pipeline: FloatArray | None,
) -> tuple[FloatArray, BoolArray, FloatArray, NDArray[np.int64], BoolArray]:
    tau = params.delay_s
    a_max = params.max_decel_m_s2
    a = a_max * BRAKE_SHARE  # what the barrier brakes with along any one line
    h = params.hysteresis_m
    sep = params.min_separation_m
    vmax = params.max_speed_m_s
    flat_n = Pf.shape[0]
    all_active = bool(Af.all())

    speed = np.sqrt(np.einsum("nd,nd->n", Vf, Vf))
    v_act = float(speed[Af].max()) if Af.any() else 0.0
    v_in = 0.0 if all_active else float(speed[~Af].max())
    u_max = float(Uf.max()) if flat_n else 0.0

    cmd_speed = np.sqrt(np.einsum("nd,nd->n", Cf, Cf))
    search = _Search(P, A, obs, rows)

    # Each vehicle's search radius: beyond it no edge limit can bind (the limit of an edge
    # whose gap share exceeds need(X) is above X, the larger of the command's and the
    # velocity's speeds) and no gap is the nearest (which sets the speed cap). The cap is
    # bounded above from the nearest distances alone.
    u_min = float(Uf.min()) if flat_n else 0.0
    g_ub = np.minimum(search.nearest_vehicle - sep - Uf - u_min, search.nearest_obstacle - sep - Uf)
    if capped_old.any():
        g_ub = g_ub - h * capped_old
    with np.errstate(invalid="ignore"):
        cap_ub = np.where(np.isinf(g_ub), vmax, np.minimum(vmax, _speed_limit(g_ub, tau, a)))
    x_ub = np.maximum(np.minimum(cap_ub, cmd_speed), speed)
    need_ub = (np.maximum(x_ub, speed + a_max * tau) * tau + x_ub * np.maximum(cap_ub, speed) / (2.0 * a)
               + h)
    with np.errstate(invalid="ignore"):
        r_veh = np.maximum(sep + Uf + u_max + 2.0 * need_ub, search.nearest_vehicle + (u_max - u_min))
        r_obs = np.maximum(sep + Uf + need_ub, search.nearest_obstacle)
    if not all_active:
        c_rel = vmax + v_in
        s_rel = max(c_rel, v_act + v_in + a_max * tau)
        g_rel = s_rel * tau + c_rel * max(c_rel, v_act + v_in) / (2.0 * a)
        r_veh = np.maximum(r_veh, sep + Uf + u_max + h + g_rel)
    r_veh = np.where(np.isfinite(r_veh), r_veh, 0.0) * _RADIUS_SLACK + 1e-9
    r_obs = np.where(np.isfinite(r_obs), r_obs, 0.0) * _RADIUS_SLACK + 1e-9
    edges = _merge(search.vehicle_edges(r_veh), search.obstacle_edges(r_obs))

    out = Cf.copy()
    limit = np.full(flat_n, vmax)

    if edges.src.size == 0:
        over = Af & (cmd_speed > vmax)
        if over.any():
            out[over] *= (vmax / cmd_speed[over])[:, None]
        intervened = Af & np.any(out != Cf, axis=-1)
        return out, intervened, limit, np.zeros(0, np.int64), over

    # Phase 1, every edge: the gaps, and the speed cap from the nearest of them.
    src, obj, dist = edges.src, edges.obj, edges.dist
    is_veh = obj < n
    dst = np.where(is_veh, (src // n) * n + np.minimum(obj, n - 1), 0)
    gap_full = dist - sep - Uf[src] - np.where(is_veh, Uf[dst], 0.0)
    starts, owner, _ = _segments(src)
    g_near = np.full(flat_n, np.inf)
    g_near[owner] = np.minimum.reduceat(gap_full, starts)
    if capped_old.any():
        g_near = g_near - h * capped_old
    cap = np.where(np.isinf(g_near), vmax, np.minimum(vmax, _speed_limit(g_near, tau, a)))
    over = Af & (cmd_speed > cap)
    c = Cf.copy()
    if over.any():
        c[over] *= (cap[over] / cmd_speed[over])[:, None]

    # Phase 2, only edges that can bind this command or this velocity: the limit of an edge
    # whose gap share exceeds g_need(X) is above X, the larger of the vehicle's speeds.
    x_i = np.maximum(np.minimum(cap, cmd_speed), speed)
    need_i = np.maximum(x_i, speed + a_max * tau) * tau + x_i * np.maximum(cap, speed) / (2.0 * a) + h
    keep = np.where(is_veh, 0.5 * gap_full, gap_full) < need_i[src]
    if not all_active:
        keep |= is_veh & ~Af[dst]  # unguarded neighbours: judged in their frame below
    keep &= dist > 0.0  # coincident points have no direction to limit; the speed cap holds them
    if not keep.any():
        intervened = Af & np.any(c != Cf, axis=-1)
        out[Af] = c[Af]
        limit[Af] = cap[Af]
        return out, intervened, limit, np.zeros(0, np.int64), over
    src, obj, dst, is_veh, gap_full = src[keep], obj[keep], dst[keep], is_veh[keep], gap_full[keep]
    dist = dist[keep]
    nrm = edges.offset[keep] / dist[:, None]
    keys = src.astype(np.int64) * (n + k_all) + obj
    if engaged_old is not None and engaged_old.size:
        at = np.minimum(np.searchsorted(engaged_old, keys), engaged_old.size - 1)
        was = engaged_old[at] == keys
    else:
        was = None

    sp_i = speed[src]
    sp_j = speed[dst]
    vi_n = np.einsum("ed,ed->e", Vf[src], nrm)
    vj_n = np.where(is_veh, np.einsum("ed,ed->e", Vf[dst], nrm), 0.0)  # > 0: j moves away from i
    pair = is_veh if all_active else is_veh & Af[dst]
    # A guarded neighbour moving away cannot stop in less than recede^2 / (2 a_max): that
    # much of the gap is credited to i (Shalev-Shwartz et al.'s safe following distance).
    recede = np.where(pair, np.maximum(vj_n, 0.0), 0.0)
    share = 0.5 * gap_full + recede * recede / (2.0 * a_max)
    # The share may have been larger when the pipeline's commands were chosen.
    s_pair = 0.5 * (sp_i + sp_j) + recede + 0.5 * a_max * tau
    cap_i = cap[src]
    reach = np.maximum(cap_i, sp_i)  # speed bound for the straight stop, now and as commanded
    sent = None
    if pipeline is not None:
        sent = np.einsum("wed,ed->we", pipeline[:, src], nrm).max(axis=0)
    if all_active:
        gap = np.where(is_veh, share, gap_full)
        bound = _edge_limit(gap - h * was if was is not None else gap, vi_n,
                            np.where(is_veh, s_pair, sp_i), reach, tau, a, a_max, sent)  # c . n <= bound
    else:
        moving = is_veh & ~Af[dst]
        gap = np.where(pair, share, gap_full)
        vref = np.where(moving, vj_n, 0.0)  # the object's speed along n (0 unless moving)
        rel = Vf[src] - np.where(moving[:, None], Vf[dst], 0.0)
        rel_speed = np.sqrt(np.einsum("ed,ed->e", rel, rel))
        s_past = np.where(pair, s_pair, np.where(moving, rel_speed, sp_i))
        reach = np.where(moving, np.maximum(cap_i + sp_j, rel_speed), reach)
        if sent is not None:
            sent = sent - vref
        bound = _edge_limit(gap - h * was if was is not None else gap, vi_n - vref, s_past, reach,
                            tau, a, a_max, sent) + vref  # in the world frame
    starts, owner, seg = _segments(src)
    if not all_active:
        # Getting out of an unguarded vehicle's way may take more speed than the cap allows.
        flee = np.zeros(flat_n)
        flee[owner] = np.maximum.reduceat(-bound, starts)
        cap = np.maximum(cap, np.minimum(flee, vmax))

    cn = np.einsum("ed,ed->e", c[src], nrm)
    binding = cn > bound
    engaged_new = keys[binding]
    # Moving towards an object faster than allowed now: the vehicle must brake along n.
    braking = vi_n > bound

    limit[Af] = cap[Af]
    limit[owner] = np.minimum(cap[owner], np.minimum.reduceat(np.maximum(bound, 0.0), starts))
    limit[~Af] = vmax

    act = binding | braking
    if act.any():
        # Only the vehicles with a binding edge or braking to do, and all of their edges, go on.
        sel = np.logical_or.reduceat(act, starts)[seg]
        s_src = src[sel]
        s_starts, s_owner, s_seg = _segments(s_src)
        s_nrm, s_bound, s_cn = nrm[sel], bound[sel], cn[sel]
        # The direction each vehicle has to brake in: its excesses, command's and velocity's.
        excess = np.maximum(s_cn - s_bound, 0.0) + np.maximum(vi_n[sel] - s_bound, 0.0)
        brake_dir = np.add.reduceat(excess[:, None] * s_nrm, s_starts, axis=0)
        _brake_first(c, brake_dir, Vf, s_owner)
        _project(c, s_src, s_seg, s_starts, s_owner, s_nrm, s_bound)
        _shrink(c, s_src, s_starts, s_owner, s_nrm, s_bound, cap)

    out[Af] = c[Af]
    intervened = Af & np.any(out != Cf, axis=-1)
    return out, intervened, limit, engaged_new, over


@functools.cache
def _combinations(m: int, k: int) -> tuple[IntArray, ...]:
    """The k-subsets of range(m), as k index arrays."""
    return tuple(np.array(x, np.intp) for x in zip(*itertools.combinations(range(m), k), strict=True))


def _project(c: FloatArray, src: IntArray, seg: IntArray, starts: IntArray, owner: IntArray,
             nrm: FloatArray, bound: FloatArray) -> None:
    """Replace each vehicle's command (in place) by its projection on its half-spaces ``c . n_e <= b_e``.

    Exact for the ``PROJECTION_EDGES`` tightest constraints of each vehicle: the nearest
    point of a polytope is the nearest feasible one among the command itself and its
    projections on the affine hulls of one, two or three of the constraints (in 2-D and
    3-D these are all the faces). A pure function of each vehicle's set of edges, so
    the order of vehicles and edges does not matter; constraints beyond the tightest
    few are left to the final scaling.
    """
    c_e = c[src]
    slack = bound - np.einsum("ed,ed->e", c_e, nrm)
    # Zero is admissible when every bound is >= 0, so the projection lies within |c| of c
    # and a constraint with more slack than |c| cannot touch it.
    reach = np.sqrt(np.einsum("ed,ed->e", c_e, c_e))
    rel = (slack < reach + _RESIDUAL_M_S) | (bound < 0.0)
    if not rel.any():
        return
    if not rel.all():
        src, nrm, bound, slack = src[rel], nrm[rel], bound[rel], slack[rel]
        starts, owner, seg = _segments(src)
    count = np.diff(np.r_[starts, src.size])
    # Vehicles with one, two, or more constraints are solved apart: the candidates grow
    # with the number of constraints, and most vehicles have one or two.
    one = count == 1
    if one.any():  # the projection on a half-space
        e = starts[one]
        viol = -slack[e]
        hit = viol > 0.0
        c[owner[one][hit]] -= viol[hit, None] * nrm[e[hit]]
    two = count == 2
    if two.any():
        _project_two(c, owner[two], starts[two], nrm, bound)
    more = count >= 3
    if more.any():
        if more.all():
            _project_group(c, src, seg, starts, owner, nrm, bound, slack)
        else:
            e_in = more[seg]
            s_src = src[e_in]
            s_starts, s_owner, s_seg = _segments(s_src)
            _project_group(c, s_src, s_seg, s_starts, s_owner, nrm[e_in], bound[e_in], slack[e_in])


def _project_two(c: FloatArray, owner: IntArray, first: IntArray, nrm: FloatArray, bound: FloatArray) -> None:
    """The projection on two half-spaces (edges ``first`` and ``first + 1`` of each vehicle)."""
    n1, n2 = nrm[first], nrm[first + 1]
    b1, b2 = bound[first], bound[first + 1]
    cs = c[owner]
    r1 = np.einsum("vd,vd->v", n1, cs) - b1  # > 0: violated
    r2 = np.einsum("vd,vd->v", n2, cs) - b2
    g12 = np.einsum("vd,vd->v", n1, n2)
    tol = _RESIDUAL_M_S
    # On plane 1 (|n| = 1): c - r1 n1, admissible if it satisfies 2; likewise on plane 2.
    x1 = cs - r1[:, None] * n1
    ok1 = r2 - r1 * g12 <= tol
    x2 = cs - r2[:, None] * n2
    ok2 = r1 - r2 * g12 <= tol
    det = 1.0 - g12 * g12
    ok12 = det > 1e-12
    inv = np.where(ok12, 1.0 / np.where(ok12, det, 1.0), 0.0)
    mu1 = (r1 - g12 * r2) * inv
    mu2 = (r2 - g12 * r1) * inv
    x12 = cs - mu1[:, None] * n1 - mu2[:, None] * n2
    d1 = np.where(ok1, r1 * r1, np.inf)
    d2 = np.where(ok2, r2 * r2, np.inf)
    dx = x12 - cs
    d12 = np.where(ok12, np.einsum("vd,vd->v", dx, dx), np.inf)
    x = np.where((d1 <= d2)[:, None], x1, x2)
    dmin = np.minimum(d1, d2)
    x = np.where((d12 < dmin)[:, None], x12, x)
    dmin = np.minimum(dmin, d12)
    fine = (r1 <= tol) & (r2 <= tol)  # the command itself is admissible
    move = ~fine & np.isfinite(dmin)
    c[owner[move]] = x[move]


def _project_group(c: FloatArray, src: IntArray, seg: IntArray, starts: IntArray, owner: IntArray,
                   nrm: FloatArray, bound: FloatArray, slack: FloatArray) -> None:
    nv = owner.size
    d = c.shape[1]
    cs = c[owner]
    width = int(np.diff(np.r_[starts, src.size]).max())
    rank = np.arange(src.size) - starts[seg]
    eid = np.full((nv, width), -1, np.intp)
    eid[seg, rank] = np.arange(src.size)
    m = min(PROJECTION_EDGES, width)
    if width > m:
        # The tightest m, ties broken by the constraint itself (not by its place in the list),
        # so that the same set of constraints is kept in any order of vehicles and edges.
        pad0 = eid < 0
        e0 = np.where(pad0, 0, eid)
        bnd = np.where(pad0, 0.0, bound[e0])
        nr = np.where(pad0[..., None], 0.0, nrm[e0])
        tight = np.where(pad0, np.inf, slack[e0])
        order = np.lexsort([bnd, *(nr[..., k] for k in range(d - 1, -1, -1)), tight], axis=1)
        s_b = np.take_along_axis(bnd, order, axis=1)
        s_n = np.take_along_axis(nr, order[..., None], axis=1)
        s_t = np.take_along_axis(tight, order, axis=1)
        # Copies of one constraint (an obstacle point given twice) are neighbours once sorted:
        # they count once, the copies go behind everything else.
        dup = np.zeros(order.shape, np.bool_)
        dup[:, 1:] = (s_b[:, 1:] == s_b[:, :-1]) & np.all(s_n[:, 1:] == s_n[:, :-1], axis=2)
        back = np.argsort(dup, axis=1, kind="stable")
        order = np.take_along_axis(order, back, axis=1)
        ranked = np.take_along_axis(np.where(dup, np.inf, s_t), back, axis=1)
        # Constraints tied with the m-th stay in too: a symmetric situation has no fair pick.
        cut = ranked[:, m - 1:m]
        margin = 1e-12 * (1.0 + np.abs(np.where(np.isfinite(cut), cut, 0.0)))
        tied = np.isfinite(ranked) & (ranked <= cut + margin)
        over = tied.sum(axis=1) > PROJECTION_EDGES_TIED
        if over.any():  # too many ties: keep only those strictly tighter than the tie
            tied[over] &= ranked[over] < cut[over] - margin[over]
        m = max(1, min(int(tied.sum(axis=1).max()), PROJECTION_EDGES_TIED))
        eid = np.where(tied[:, :m], np.take_along_axis(eid, order[:, :m], axis=1), -1)
    else:
        eid = eid[:, :m]
    pad = eid < 0
    if pad.any():
        N = np.where(pad[..., None], 0.0, nrm[eid])  # (V, m, D)
        b = np.where(pad, _FAR_M_S, bound[eid])      # (V, m); padding never binds
    else:
        N, b = nrm[eid], bound[eid]
    r = np.einsum("vmd,vd->vm", N, cs) - b       # > 0: violated

    cands = [cs[:, None, :]]
    valid = [np.ones((nv, 1), np.bool_)]
    # One constraint: its hyperplane.
    nn = np.einsum("vmd,vmd->vm", N, N)
    ok1 = nn > 0.0
    mu = np.where(ok1, r / np.where(ok1, nn, 1.0), 0.0)
    cands.append(cs[:, None, :] - mu[..., None] * N)
    valid.append(ok1)
    if d >= 2 and m >= 2:
        e, f = _combinations(m, 2)
        ne, nf = N[:, e], N[:, f]
        gee, gff = nn[:, e], nn[:, f]
        gef = np.einsum("vpd,vpd->vp", ne, nf)
        det = gee * gff - gef * gef
        ok2 = det > 1e-12 * np.maximum(gee * gff, 1e-300)
        inv = np.where(ok2, 1.0 / np.where(ok2, det, 1.0), 0.0)
        re, rf = r[:, e], r[:, f]
        mue = (gff * re - gef * rf) * inv
        muf = (gee * rf - gef * re) * inv
        cands.append(cs[:, None, :] - mue[..., None] * ne - muf[..., None] * nf)
        valid.append(ok2)
    if d == 3 and m >= 3:
        e, f, g = _combinations(m, 3)
        n1, n2, n3 = N[:, e], N[:, f], N[:, g]
        c23, c31, c12 = np.cross(n2, n3), np.cross(n3, n1), np.cross(n1, n2)
        det3 = np.einsum("vtd,vtd->vt", n1, c23)
        scale = np.sqrt(nn[:, e] * nn[:, f] * nn[:, g])
        ok3 = np.abs(det3) > 1e-9 * np.maximum(scale, 1e-300)
        inv3 = np.where(ok3, 1.0 / np.where(ok3, det3, 1.0), 0.0)
        cands.append((b[:, e, None] * c23 + b[:, f, None] * c31 + b[:, g, None] * c12) * inv3[..., None])
        valid.append(ok3)
    x = np.concatenate(cands, axis=1)  # (V, C, D)
    viol = np.matmul(x, N.transpose(0, 2, 1)) - b[:, None, :]  # (V, C, m)
    feasible = np.concatenate(valid, axis=1) & (viol.max(axis=2) <= _RESIDUAL_M_S)
    dx = x - cs[:, None, :]
    dist2 = np.where(feasible, np.einsum("vcd,vcd->vc", dx, dx), np.inf)
    best = np.argmin(dist2, axis=1)
    found = np.isfinite(dist2[np.arange(nv), best])
    choice = x[np.arange(nv), best]
    moved = found & (best > 0)  # best == 0: the command was feasible already
    c[owner[moved]] = choice[moved]


def _brake_first(c: FloatArray, brake_dir: FloatArray, vel: FloatArray, owner: IntArray) -> None:
    """While a vehicle has to brake, limit the turn it is asked for to the braking itself.

    An autopilot that applies one acceleration limit to the whole velocity error (the
    usual tilt-limited velocity loop) spends it on turning and braking alike. Along
    ``u = brake_dir / |brake_dir|`` (one row per ``owner``: the sum of the vehicle's
    excesses over its edge limits times their directions) the change from the current
    velocity is a braking ``du``; the part of the change across ``u`` is cut to
    ``TURN_RATIO * du``, so at least ``1 / sqrt(1 + TURN_RATIO^2)`` of the acceleration
    brakes along u: what the barrier plans with (``BRAKE_SHARE``).
    """
    bn = np.sqrt(np.einsum("od,od->o", brake_dir, brake_dir))
    has = bn > 0.0
    if not has.any():
        return
    rows = owner[has]
    u = brake_dir[has] / bn[has, None]
    change = c[rows] - vel[rows]
    du = -np.einsum("od,od->o", change, u)  # > 0: braking along u
    across = change + du[:, None] * u
    an = np.sqrt(np.einsum("od,od->o", across, across))
    allowed = TURN_RATIO * np.maximum(du, 0.0)
    cut = an > allowed
    if not cut.any():
        return
    keep = allowed[cut] / an[cut]
    c[rows[cut]] -= (1.0 - keep)[:, None] * across[cut]


def _shrink(c: FloatArray, src: IntArray, starts: IntArray, owner: IntArray, nrm: FloatArray,
            bound: FloatArray, cap: FloatArray) -> None:
    """Scale commands towards zero (in place) until the speed cap and every bound >= 0 hold.

    Zero satisfies them all, so after this no vehicle is asked to close on a guarded
    neighbour or an obstacle faster than its limit, whatever the projection left.
    """
    sp = np.sqrt(np.einsum("od,od->o", c[owner], c[owner]))
    long = sp > cap[owner]
    if long.any():
        c[owner[long]] *= (cap[owner[long]] / sp[long])[:, None]
    cn = np.einsum("ed,ed->e", c[src], nrm)
    # Rounding left by the projection (1e-16 m/s) is no reason to stop a vehicle dead.
    need = (cn > bound + _RESIDUAL_M_S) & (bound >= 0.0)
    if not need.any():
        return
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(need, bound / np.where(need, cn, 1.0), 1.0)
    lam = np.minimum.reduceat(ratio, starts)
    shrink = lam < 1.0
    c[owner[shrink]] *= lam[shrink, None]
