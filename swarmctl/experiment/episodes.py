"""Batched fast-time episodes: many episodes step together along compute's batch axis.

This module owns the episode loop of reproduction.md, made configurable by
``ProcedureSpec``: each frame runs ``updates_per_frame`` updates (law, dynamics,
world edges), then the crash checks (obstacles always, drone pairs from
``drone_collisions_from_frame`` on), then arrival, then the compactness sample over
the drones still flying, and the frame's metrics (``FrameMetrics``: near misses, swept
checks, polarisation, connectivity, paths; they only read the states). An episode
ends when no drone is left or at its frame cap.

Updates are ``simultaneous`` (one law call for every drone) or ``sequential`` (the
authors' program: drone after drone in list order, each seeing the others' newest
state; N law calls per update). ``order`` = ``authors`` uses the authors' update
order per scheme: adaptive moves and then takes the law's command evaluated at the
moved position (``move_first``), conventional takes the command then moves
(``command_first``).

Speed: finished episodes leave the batch, and the law sees only the obstacle points
that can matter. A cKDTree over every episode's points (episodes kept apart on a
third axis) is queried with a margin; the candidate set is refreshed once any drone
has moved more than the margin since, so it is exact, not an approximation.

In a 3-D world (``world.dimensions: 3``) positions are (B, N, 3): the law sees the
obstacle columns' outline points in layers up to their tops, crashes with obstacles
are tested against the columns (``swarmctl.sim.world.column_collisions``), and the
drone-drone checks, separations and arrivals are 3-D. In 2-D every step is the code
it was before.

With a ``link``, ``sensing`` or ``guard`` section on (``spec.degraded``), the law sees
what the ground controller would (``swarmctl.experiment.sensing``): every drone's
delayed, lossy, noisy samples; its commands pass the separation guard
(``swarmctl.guard``) if enabled, and reach the drones through the link. The obstacle
candidates then cover both the true and the observed positions, so culling stays
exact. With every such option off, an update is exactly the code path it was before
they existed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from swarmctl.experiment.metrics import EpisodeResult, FrameMetrics, MetricSettings, mean_pairwise_distance
from swarmctl.experiment.scenario import episode_setup
from swarmctl.experiment.sensing import CommandLink, Observation, ObservedSwarm, link_generators
from swarmctl.experiment.spec import ExperimentSpec
from swarmctl.flocking import RULES, FlockOutput, Scheme, compute, get_law
from swarmctl.guard import GuardParams, GuardState, guard, lost_run_s
from swarmctl.sim.dynamics import DynamicsBackend, KinematicState, MulticopterDynamics, make_dynamics
from swarmctl.sim.world import (
    DENSE_MAX_DRONES,
    ObstacleField,
    WorldEdges,
    arrivals,
    column_collisions,
    column_points,
    drone_collisions,
)
from swarmctl.trace import Trace

__all__ = ["run_episodes"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_FAR = 1.0e9  # padding for absent obstacle points: beyond every range, finite when squared
_EPISODE_GAP = 1.0e7  # third-axis spacing that keeps episodes apart in the shared tree
_PARK = 1.0e9  # the guard's parking spacing for drones that are not flying
# The guard's view of the engine's models (docs/experiments.md, "The guard in the loop"):
GUARD_OUTLINE_SPACING = 0.25  # guard points along exact shapes, as a fraction of min separation
_BRAKE_SHARE = 1.0 / math.sqrt(2.0)  # of max_decel the guard's barrier brakes with (swarmctl.guard)


class _Candidates:
    """Obstacle points near each live episode's drones, refreshed when drones move far."""

    def __init__(self, points: FloatArray, radius: float, margin: float) -> None:
        # points: (B, K, D) with _FAR padding; D = 2, or 3 in a 3-D world (distances in 3-D)
        self.all_points = points
        b, k, dims = points.shape
        self.dims = dims
        valid = points[..., 0] < _FAR / 2
        self.owner_flat = np.flatnonzero(valid.reshape(-1))  # global flat index of each tree row
        flat = points.reshape(-1, dims)[self.owner_flat]
        z = (self.owner_flat // max(k, 1)).astype(np.float64) * _EPISODE_GAP
        self.tree = cKDTree(np.column_stack([flat, z])) if flat.size else None
        self.k = k
        self.b = b
        self.radius = radius + margin
        self.margin = margin
        self.points = np.zeros((0, 0, dims))
        self.reference = np.zeros((0, 0, dims))

    def refresh(self, episodes: NDArray[np.intp], position: FloatArray, active: BoolArray) -> None:
        live = episodes.size
        mask = np.zeros((self.b, self.k), dtype=bool)
        if self.tree is not None and active.any():
            rows, cols = np.nonzero(active)
            q = np.column_stack(
                [position[rows, cols, : self.dims], episodes[rows].astype(np.float64) * _EPISODE_GAP]
            )
            hits = self.tree.query_ball_point(q, self.radius, return_sorted=False)
            if len(hits):
                found = np.fromiter(
                    (j for h in hits for j in h), dtype=np.intp, count=sum(len(h) for h in hits)
                )
                mask.reshape(-1)[self.owner_flat[found]] = True
        sub = mask[episodes]
        kc = max(int(sub.sum(axis=1).max(initial=0)), 1)
        order = np.argsort(~sub, axis=1, kind="stable")[:, :kc]
        pts = np.take_along_axis(self.all_points[episodes], order[..., None], axis=1)
        keep = np.take_along_axis(sub, order, axis=1)
        pts[~keep] = _FAR
        self.points = pts.reshape(live, kc, self.dims)
        self.reference = position[..., : self.dims].copy()

    def stale(self, position: FloatArray, velocity: FloatArray, active: BoolArray, dt: float) -> bool:
        """True once a drone may be evaluated more than ``margin`` from where it was at the
        last refresh: its displacement so far plus the step it can take before (or, in
        the move-first order, for) its next evaluation, with a factor 2 of slack."""
        if not active.any():
            return False
        moved = np.linalg.norm(position[..., : self.dims] - self.reference, axis=-1)[active]
        speed = np.linalg.norm(velocity[..., : self.dims], axis=-1)[active]
        return bool(moved.max() + 2.0 * speed.max() * dt > self.margin)

    def keep(self, rows: NDArray[np.intp]) -> None:
        self.points = self.points[rows]
        self.reference = self.reference[rows]


@dataclass
class _TraceRecorder:
    """Collects one episode's per-update states and rule terms into a Trace."""

    episode: int
    units: str
    obstacle_points: FloatArray

    def __post_init__(self) -> None:
        self.time_s: list[float] = []
        self.position: list[FloatArray] = []
        self.velocity: list[FloatArray] = []
        self.active: list[BoolArray] = []
        self.weights: dict[str, list[FloatArray]] = {r: [] for r in RULES}
        self.vectors: dict[str, list[FloatArray]] = {r: [] for r in RULES}

    def record(
        self,
        t: float,
        state: KinematicState,
        active: BoolArray,
        weights: dict[str, FloatArray],
        vectors: dict[str, FloatArray],
    ) -> None:
        self.time_s.append(t)
        self.position.append(state.position.copy())
        self.velocity.append(state.velocity.copy())
        self.active.append(active.copy())
        for r in RULES:
            self.weights[r].append(weights[r].copy())
            self.vectors[r].append(vectors[r].copy())

    def trace(self, target: tuple[float, ...]) -> Trace:
        t = len(self.time_s)
        return Trace(
            time_s=np.array(self.time_s, dtype=np.float64),
            position=np.array(self.position),
            velocity=np.array(self.velocity),
            active=np.array(self.active, dtype=bool),
            weights={r: np.array(self.weights[r]) for r in RULES},
            vectors={r: np.array(self.vectors[r]) for r in RULES},
            target=np.tile(np.asarray(target, dtype=np.float64), (t, 1)),
            obstacle_points=self.obstacle_points,
            units=self.units,
        )


def _backend(spec: ExperimentSpec, scheme: Scheme) -> tuple[DynamicsBackend, bool]:
    """The dynamics backend and whether the law is evaluated at the moved position."""
    dyn = spec.dynamics
    if dyn.backend == "multicopter":
        backend = make_dynamics(
            "multicopter",
            time_constant_s=dyn.time_constant_s,
            max_accel_m_s2=dyn.max_accel_m_s2,
            wind_rejection_s=dyn.wind_rejection_s,
        )
        return backend, False
    order = spec.procedure.order
    if order == "authors":
        # The authors' order is per scheme; a plug-in law (flocking.law) not theirs steers, then moves.
        authors_scheme = scheme if spec.flocking_law is None else spec.flocking_law
        order = "move_first" if authors_scheme == "adaptive" else "command_first"
    return make_dynamics("ideal", order=order), order == "move_first"


@functools.lru_cache(maxsize=8)
def _pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    i, j = np.triu_indices(n, 1)
    return i, j


def min_separation(positions: FloatArray, active: BoolArray, dims: int = 2) -> FloatArray:
    """(B, N, D), (B, N) -> (B,): the smallest distance (x, y) between two active drones; inf if < 2.

    With ``dims=3`` the 3-D distance (x, y, z). Above ``DENSE_MAX_DRONES`` vehicles from
    each drone's nearest neighbour in a k-d tree (the pairs within rounding of the least
    distance recomputed as the dense path does).
    """
    if positions.shape[-2] > DENSE_MAX_DRONES:
        return _min_separation_near(positions, active, dims)
    i, j = _pairs(positions.shape[-2])
    x, y = positions[..., 0], positions[..., 1]
    dx = x[..., i] - x[..., j]
    dy = y[..., i] - y[..., j]
    sq = dx * dx + dy * dy
    if dims == 3:
        z = positions[..., 2]
        dz = z[..., i] - z[..., j]
        sq = sq + dz * dz
    d2 = np.where(active[..., i] & active[..., j], sq, np.inf)
    out: FloatArray = np.sqrt(d2.min(axis=-1, initial=np.inf))
    return out


def _min_separation_near(positions: FloatArray, active: BoolArray, dims: int = 2) -> FloatArray:
    out = np.full(positions.shape[0], np.inf)
    for row in range(positions.shape[0]):
        xy = positions[row, :, :dims]
        live = np.flatnonzero(active[row] & np.isfinite(xy).all(axis=-1))
        if live.size < 2:
            continue
        pts = xy[live]
        dist, near = cKDTree(pts).query(pts, k=2)
        least = float(dist[:, 1].min())
        cand = np.flatnonzero(dist[:, 1] <= least * (1.0 + 1e-9) + 1e-300)
        dx = pts[cand, 0] - pts[near[cand, 1], 0]
        dy = pts[cand, 1] - pts[near[cand, 1], 1]
        sq = dx * dx + dy * dy
        if dims == 3:
            dz = pts[cand, 2] - pts[near[cand, 1], 2]
            sq = sq + dz * dz
        out[row] = math.sqrt(float(sq.min()))
    return out


class _GuardStep:
    """The separation guard between the law and the link, for a batch of episodes.

    The guard sees the controller's view latency-compensated: each held sample moved on
    at its observed velocity for its age. Uncertainty = age x observed speed + what a
    drone braking or accelerating at ``max_decel_m_s2`` can add in that time
    (a age^2 / 2) + the position noise's sigma. Delay = the command's way to the drone
    (latency + jitter, when commands cross the link) + one update + the multicopter's
    velocity time constant + the run of lost commands a command may outlive
    (:func:`swarmctl.guard.lost_run_s`), unless ``guard.delay_s`` says otherwise.

    Position noise counts as ``guard.noise_sigmas`` (k) x its sigma: a drone's 2-D error
    exceeds k sigma with probability exp(-k^2/2) (61% at k = 1, 1.1% at 3, 4e-6 at 5).
    With a wind the guard works in ground velocities, as the drones fly them: it is
    given command + the wind the drones' next step adds (the wind, or with
    ``dynamics.wind_rejection_s`` what their velocity loops have not yet taken out) and
    the drone gets the result minus that back, so a brake it commands is a brake over
    ground. With crashes against exact shapes
    (``collide_with: shapes``) the guard keeps its distance from points along the
    shapes' outlines, its minimum separation raised so that it covers the outline
    between two points (``_guard_points``).

    A drone is guarded from the first update it is clear of every other by the
    guard's margin and its closing speed towards each fits in its half of the gap
    (``_engage``; at the first update the drones sit at their known starts, so only
    the position error counts); until then the guard sees it as a moving obstacle.
    With ``guard.engage: at_start`` every drone is guarded from the guard's first update
    (at rest there, when the guard starts with the episode), whatever its margins.
    In a scenario that starts its drone-drone crash checks later
    (``drone_collisions_from_frame`` > 0, a grace period for the random starts to
    spread out), every flying drone is guarded from that frame on, whatever its state.

    The guard is called on the whole original batch every update, finished episodes
    and drones that left parked far away as inactive, so its hysteresis state keeps
    its keys (flat drone index, obstacle row). (The guard sizes its edge search over
    the whole batch, so round-off can still depend on the batch: the runner fixes the
    chunking of guarded runs, ``GUARD_CHUNK``.) With ``guard.obstacles`` every episode's obstacle
    points are passed, each episode lifted to its own height on an extra axis (drones
    and points of one episode share it exactly, so distances within an episode are
    the plane's, bit for bit, and episodes never see each other's points).
    """

    def __init__(
        self,
        spec: ExperimentSpec,
        shape: tuple[int, int, int],
        points: FloatArray | None,
        min_separation: float | None = None,
    ) -> None:
        g = spec.guard
        dyn = spec.dynamics
        link = spec.link
        if g.delay_s is not None:
            delay = g.delay_s
        else:
            delay = dyn.dt + (dyn.time_constant_s if dyn.backend == "multicopter" else 0.0)
            if link.enabled and link.commands:
                delay += (link.latency_ms + link.jitter_ms) / 1000.0
                delay += lost_run_s(link.loss, dyn.dt)  # a command may outlive lost successors
        self.params = GuardParams(
            min_separation_m=min_separation if min_separation is not None else guard_separation(spec),
            max_decel_m_s2=g.max_decel_m_s2,
            delay_s=delay,
            max_speed_m_s=spec.flocking.max_speed + float(np.hypot(*dyn.wind)),
            hysteresis_m=g.hysteresis_m,
        )
        self.sigma = g.noise_sigmas * spec.sensing.gps_noise_m if spec.sensing.enabled else 0.0
        self.state = GuardState()
        b, n, _ = shape
        self.shape = shape
        self.engaged = np.zeros((b, n), dtype=bool)
        # A scenario that gives the random starts time to spread out before it counts
        # drone-drone crashes: from its first check on, every flying drone is guarded.
        grace = spec.procedure.drone_collisions_from_frame
        self.take_all_from = grace if grace > 0 else None
        # engage: at_start: every drone is guarded from the guard's first update on.
        self.take_all_at_start = g.engage == "at_start"
        self.frame = 0  # set by the episode loop before each call
        self.calls = 0
        # Parking places for drones not flying: far from everything and from each other.
        self.park = np.zeros(shape)
        self.park[..., 1] = _PARK * (1.0 + np.arange(b * n, dtype=np.float64).reshape(b, n))
        self.lift: FloatArray | None = None
        self.obstacle_points: FloatArray | None = None
        if g.obstacles and points is not None:
            self.lift = (np.arange(b, dtype=np.float64) * _EPISODE_GAP)[:, None, None] * np.ones((b, n, 1))
            k = points.shape[1]
            pts = np.where(points < _FAR / 2, points, np.nan)
            z = np.repeat(np.arange(b, dtype=np.float64) * _EPISODE_GAP, k)[:, None]
            self.obstacle_points = np.column_stack([pts.reshape(b * k, 2), z])

    @staticmethod
    def predict(obs: Observation) -> FloatArray:
        out: FloatArray = obs.position + obs.velocity * obs.age_s[..., None]
        return out

    def __call__(
        self,
        live: NDArray[np.intp],
        obs: Observation,
        predicted: FloatArray,
        command: FloatArray,
        active: BoolArray,
        wind: FloatArray | None = None,
    ) -> tuple[FloatArray, NDArray[np.int64]]:
        """(guarded commands, interventions per episode) for the live rows.

        ``wind``: what the drones' next step adds to their commands over ground (the
        wind, or with wind rejection what the velocity loop has not yet taken out),
        broadcastable to ``command``; None for none.
        """
        speed = np.sqrt(np.einsum("...d,...d->...", obs.velocity, obs.velocity))
        age = obs.age_s
        a = self.params.max_decel_m_s2
        unc = age * speed + 0.5 * a * age * age + self.sigma
        b, n, d = self.shape
        where = active[..., None]
        pos = self.park.copy()
        pos[live] = np.where(where, predicted, self.park[live])
        vel = np.zeros(self.shape)
        vel[live] = np.where(where, obs.velocity, 0.0)
        cmd = np.zeros(self.shape)
        # Over ground: the drone flies command + the wind its velocity loop has not taken out.
        cmd[live] = command if wind is None else np.where(where, command + wind, 0.0)
        uncertainty = np.zeros((b, n))
        uncertainty[live] = np.where(active, unc, 0.0)
        if self.calls == 0 and self.take_all_at_start:
            self.engaged[live] |= active
        elif self.calls == 0 and self.frame == 1:
            # The first update: every drone sits at its start, known to the controller, and
            # no command has reached it yet; only its position error is uncertain.
            self._engage(live, predicted, obs.velocity, speed, np.full_like(unc, self.sigma), active)
        else:
            self._engage(live, predicted, obs.velocity, speed, unc, active)
        self.calls += 1
        act = np.zeros((b, n), dtype=bool)
        act[live] = active & self.engaged[live]
        if self.lift is not None:
            pos = np.concatenate([pos, self.lift], axis=-1)
            vel = np.concatenate([vel, np.zeros((b, n, 1))], axis=-1)
            cmd = np.concatenate([cmd, np.zeros((b, n, 1))], axis=-1)
        result = guard(
            pos,
            vel,
            cmd,
            self.params,
            uncertainty_m=uncertainty,
            obstacles=self.obstacle_points,
            active=act,
            state=self.state,
        )
        changed = np.asarray(result.intervened, dtype=bool)[live] & active
        out: FloatArray = np.where(where, result.velocity[live][..., :d], 0.0)
        if wind is not None:
            # Back to the air mass; an unchanged command is the law's, bit for bit.
            out = np.where(changed[..., None], out - wind, np.where(where, command, 0.0))
        count: NDArray[np.int64] = changed.sum(axis=1)
        return out, count

    def _engage(
        self,
        live: NDArray[np.intp],
        predicted: FloatArray,
        velocity: FloatArray,
        speed: FloatArray,
        unc: FloatArray,
        active: BoolArray,
    ) -> None:
        """Engage, for good, every flying drone whose state is safe for the guard.

        Safe (the guard's premise, edge by edge): towards every other drone it is
        outside the margin (the gap left after the minimum separation and both
        uncertainties is not negative), and its stopping distance along the line to
        it (closing speed x delay + closing speed x speed / 2a, a the share of
        max_decel the guard's barrier brakes with) fits in its half of that gap. The
        guard holds any pair inside its margin, so a drone that starts that close to
        another flies the law's commands, a moving obstacle to the guarded ones,
        until it is clear. (Counting the whole speed rather than the closing speed
        leaves a drone that flies alongside others unguarded for good.)
        """
        waiting = active & ~self.engaged[live]
        if not waiting.any():
            return
        if self.take_all_from is not None and self.frame >= self.take_all_from:
            self.engaged[live] |= waiting
            return
        p = self.params
        n = predicted.shape[-2]
        diff = predicted[..., None, :, :2] - predicted[..., :, None, :2]  # [i, j]: j - i
        dist = np.sqrt(np.einsum("...ijd,...ijd->...ij", diff, diff))
        unit = diff / np.maximum(dist, 1e-12)[..., None]
        closing = np.maximum(np.einsum("...ijd,...id->...ij", unit, velocity[..., :2]), 0.0)
        gap = dist - unc[..., :, None] - unc[..., None, :] - p.min_separation_m
        brake = _BRAKE_SHARE * p.max_decel_m_s2
        stop = closing * p.delay_s + closing * speed[..., :, None] / (2.0 * brake)
        pair = active[..., :, None] & active[..., None, :] & ~np.eye(n, dtype=bool)
        clear = ~(pair & ((gap < 0.0) | (gap < 2.0 * stop))).any(axis=-1)
        self.engaged[live] |= waiting & clear


def guard_separation(spec: ExperimentSpec) -> float:
    """The guard's ``min_separation_m`` as the file says it (default: the collision distance)."""
    g = spec.guard
    return g.min_separation_m if g.min_separation_m is not None else spec.procedure.collision_distance


def _guard_points(field: ObstacleField, separation: float) -> tuple[FloatArray, float]:
    """The points the guard keeps its distance from, and the separation to ask of it.

    Crashes against the sampled points (``collide_with: points``): those points and
    ``separation``, as they are. Against the exact shapes: point obstacles as they
    are, polygon edges and circles sampled at most s = ``GUARD_OUTLINE_SPACING`` x
    ``separation`` apart, corners included, and the separation raised to
    sqrt(D^2 + (s/2)^2), plus a circle's sagitta: a drone that far from both ends of
    a piece of outline is at least D from all of it. (The shapes' avoidance points,
    36 per paper diamond about 1 m apart and without its right corner, leave up to
    0.2 m.) The raise depends on s and the circles' radii only, not on the layout,
    so the episodes of one scenario get the same guard whatever their batch.
    """
    if field.collide_with == "points":
        return field.points, separation
    s = GUARD_OUTLINE_SPACING * separation
    pts: list[FloatArray] = [field.solid_points]
    sag = 0.0
    for a, b in field.segments:
        k = max(1, math.ceil(float(np.linalg.norm(b - a)) / s))
        pts.append(a + (np.arange(k, dtype=np.float64) / k)[:, None] * (b - a))
    for x, y, r in field.circles:
        k = max(8, math.ceil(2.0 * math.pi * r / s))  # chords at most s
        ang = 2.0 * math.pi * np.arange(k, dtype=np.float64) / k
        pts.append(np.column_stack([x + r * np.cos(ang), y + r * np.sin(ang)]))
        sag = max(sag, r * (1.0 - math.cos(math.pi / k)))
    return np.concatenate(pts), math.sqrt(separation**2 + (s / 2.0) ** 2) + sag


def _metric_settings(
    spec: ExperimentSpec, obstacles: Literal["none", "points", "shapes", "columns"]
) -> MetricSettings:
    proc = spec.procedure
    return MetricSettings(
        collision_distance=proc.collision_distance,
        near_miss_distance=proc.near_miss,
        perception_radius=spec.flocking.perception_radius,
        frame_time=proc.updates_per_frame * spec.dynamics.dt,
        checks_from_frame=proc.drone_collisions_from_frame,
        target=spec.target,
        arrival_radius=spec.arrival_radius,
        wrap=spec.world_size if spec.edges == "wrap" else None,
        obstacles=obstacles,
        dimensions=spec.dimensions,
    )


def run_episodes(
    spec: ExperimentSpec,
    scheme: Scheme,
    episodes: Sequence[int],
    trace_episode: int | None = None,
    on_finished: Callable[[int], None] | None = None,
) -> tuple[list[EpisodeResult], Trace | None]:
    """Run the given episode indices of ``spec`` under ``scheme``, all in one batch.

    Returns the results (in the order of ``episodes``) and the trace of
    ``trace_episode`` if it is among them. ``on_finished(count)`` is called as
    episodes end (for progress bars).
    """
    idx = np.asarray(list(episodes), dtype=np.intp)
    b = idx.size
    n = spec.drones
    proc = spec.procedure
    params = spec.flocking
    dt = spec.dynamics.dt
    backend, law_after_move = _backend(spec, scheme)
    dims = spec.dimensions
    edges = WorldEdges(spec.edges, spec.world_size, spec.ceiling if dims == 3 else None)
    target = np.asarray(spec.target, dtype=np.float64)
    wind = np.asarray(spec.dynamics.wind, dtype=np.float64)
    if dims == 3:
        wind = np.append(wind, 0.0)  # a horizontal wind
    wind_arg = wind if np.any(wind != 0.0) else None
    rejects_wind = wind_arg is not None and spec.dynamics.wind_rejection_s > 0.0
    cap = proc.frame_cap(scheme)
    cd = proc.collision_distance

    setups = [episode_setup(spec, int(e)) for e in idx]
    fields = [f for _, f in setups]
    position = np.stack([s for s, _ in setups]).astype(np.float64)
    velocity = np.zeros_like(position)
    state = KinematicState(position, velocity)
    active = np.ones((b, n), dtype=bool)

    k_max = max(f.points.shape[0] for f in fields)
    has_obstacles = k_max > 0
    points_mode = all(f.collide_with == "points" for f in fields)
    # 3-D: the crash checks are against the columns over every field (points or shapes).
    stacked = ObstacleField.stack(fields) if has_obstacles and (dims == 3 or not points_mode) else None
    cands: _Candidates | None = None
    if has_obstacles:
        if dims == 3:
            # The law sees each column's outline in layers up to its top (or the ceiling).
            top = spec.layout.height if spec.layout.height is not None else spec.ceiling
            layered = [column_points(f.points, top, spec.layout.layer_spacing) for f in fields]
            pts = np.full((b, max(p.shape[0] for p in layered), 3), _FAR)
            for i, lp in enumerate(layered):
                pts[i, : lp.shape[0]] = lp
        else:
            pts = np.full((b, k_max, 2), _FAR)
            for i, f in enumerate(fields):
                pts[i, : f.points.shape[0]] = f.points
        reach = max(params.avoidance_range, cd)
        if spec.flocking_law is not None:  # a plug-in law (flocking.law) may look farther
            reach = max(reach, get_law(spec.flocking_law).obstacle_range(params))
        cands = _Candidates(pts, reach, margin=0.25 * reach)  # fastest of 0.1, 0.25, 0.5

    # The controller's view (only when a link, sensing or guard option is on).
    observed: ObservedSwarm | None = None
    command_link: CommandLink | None = None
    guard_step: _GuardStep | None = None
    if spec.degraded:
        gens = [link_generators(spec.seed, int(e)) for e in idx]
        observed = ObservedSwarm(spec.link, spec.sensing, dt, gens, state.position, state.velocity)
        if spec.link.enabled and spec.link.commands:
            command_link = CommandLink(spec.link, dt, gens, state.position.shape)
        if spec.guard.enabled:
            all_points = None
            separation = guard_separation(spec)
            if has_obstacles and spec.guard.obstacles:
                seen = [_guard_points(f, separation) for f in fields]
                all_points = np.full((b, max(p.shape[0] for p, _ in seen), 2), _FAR)
                for i, (p, _) in enumerate(seen):
                    all_points[i, : p.shape[0]] = p
                separation = max(sep for _, sep in seen)
            guard_step = _GuardStep(spec, (b, n, position.shape[-1]), all_points, separation)
    guard_from = spec.guard.from_frame

    recorder: _TraceRecorder | None = None
    if trace_episode is not None and trace_episode in set(idx.tolist()):
        pos_in = int(np.flatnonzero(idx == trace_episode)[0])
        recorder = _TraceRecorder(trace_episode, spec.units, fields[pos_in].points)

    live = np.arange(b, dtype=np.intp)  # rows of the original batch still running
    comp_sum = np.zeros(b)
    comp_frames = np.zeros(b, dtype=np.int64)
    crashed_obs = np.zeros(b, dtype=np.int64)
    crashed_drone = np.zeros(b, dtype=np.int64)
    arrived = np.zeros(b, dtype=np.int64)
    frames = np.zeros(b, dtype=np.int64)
    capped = np.zeros(b, dtype=bool)
    closest = np.full(b, np.inf)
    interventions = np.zeros(b, dtype=np.int64)
    obstacle_mode: Literal["none", "points", "shapes", "columns"] = (
        "none" if not has_obstacles else "columns" if dims == 3 else "points" if stacked is None else "shapes"
    )
    metrics = FrameMetrics(_metric_settings(spec, obstacle_mode), position)
    results: dict[int, EpisodeResult] = {}
    updates = 0
    frame = 0
    if cands is not None:
        if observed is None:
            cands.refresh(live, state.position, active)
        else:
            held = observed.ring.held[0]
            cands.refresh(live, np.concatenate([state.position, held], axis=1), np.tile(active, 2))

    # flocking.law (swarmctl.flocking.laws); None = compute() under the cell's scheme, as before.
    plugin = get_law(spec.flocking_law) if spec.flocking_law is not None else None

    def law(
        pos: FloatArray, vel: FloatArray, act: BoolArray, evaluate: BoolArray | None = None
    ) -> FlockOutput:
        obstacles = cands.points if cands is not None else None
        if plugin is not None:
            return plugin(pos, vel, obstacles, target, params, act, evaluate=evaluate, dt=dt)
        return compute(pos, vel, obstacles, target, params, scheme, act, evaluate=evaluate)

    while live.size:
        frame += 1
        for _ in range(proc.updates_per_frame):
            obs: Observation | None = None
            if observed is not None:
                obs = observed.observe(updates, state.position, state.velocity)
                if cands is not None:
                    # Cover where the drones are (crash checks) and where the law sees them.
                    where = np.concatenate([state.position, obs.position], axis=1)
                    speed = np.concatenate([state.velocity, obs.velocity], axis=1)
                    both = np.tile(active, 2)
                    if cands.stale(where, speed, both, dt):
                        cands.refresh(live, where, both)
            elif cands is not None and cands.stale(state.position, state.velocity, active, dt):
                cands.refresh(live, state.position, active)
            trace_row = (
                int(np.flatnonzero(idx[live] == recorder.episode)[0])
                if recorder is not None and recorder.episode in idx[live]
                else None
            )
            if obs is not None:
                # The ground controller: the law on what it holds, the guard, the link back.
                eval_pos = obs.position + obs.velocity * dt if law_after_move else obs.position
                out = law(eval_pos, obs.velocity, active)
                command = out.velocity
                if guard_step is not None and frame >= guard_from:
                    predicted = _GuardStep.predict(obs)
                    guard_step.frame = frame
                    ground_wind = wind_arg
                    if rejects_wind:
                        assert isinstance(backend, MulticopterDynamics)
                        ground_wind = backend.unrejected_wind(state, wind_arg, dt)[0]
                    if ground_wind is not None and ground_wind.shape[-1] != command.shape[-1]:
                        ground_wind = np.pad(ground_wind, [(0, 0)] * (ground_wind.ndim - 1)
                                             + [(0, command.shape[-1] - ground_wind.shape[-1])])  # fmt: skip
                    command, count = guard_step(live, obs, predicted, command, active, ground_wind)
                    interventions[live] += count
                if command_link is not None:
                    command = command_link.send(updates, command)
                state = backend.step(state, command, dt, wind_arg, moving=active)
                weights, vectors = out.weights, out.vectors
            elif proc.update == "simultaneous":
                eval_pos = state.position + state.velocity * dt if law_after_move else state.position
                out = law(eval_pos, state.velocity, active)
                state = backend.step(state, out.velocity, dt, wind_arg, moving=active)
                weights, vectors = out.weights, out.vectors
            else:
                # Rule terms are only kept for a traced episode (they cost copies).
                weights = {r: np.zeros((live.size, n)) for r in RULES} if trace_row is not None else {}
                vectors = {r: np.zeros_like(state.velocity) for r in RULES} if trace_row is not None else {}
                for i in range(n):
                    moving = active.copy()
                    moving[:, np.arange(n) != i] = False
                    if not moving.any():
                        continue
                    eval_pos = state.position
                    if law_after_move:
                        eval_pos = state.position.copy()
                        eval_pos[:, i] += state.velocity[:, i] * dt
                    # Only drone i moves: the law evaluates its row alone.
                    out = law(eval_pos, state.velocity, active, evaluate=moving)
                    state = backend.step(state, out.velocity, dt, wind_arg, moving=moving)
                    if trace_row is not None:
                        for r in RULES:
                            weights[r][trace_row, i] = out.weights[r][trace_row, i]
                            vectors[r][trace_row, i] = out.vectors[r][trace_row, i]
            pos_e, vel_e = edges.apply(state.position, state.velocity)
            state = KinematicState(pos_e, vel_e, state.wind_rejected)
            updates += 1
            if recorder is not None and trace_row is not None:
                recorder.record(
                    updates * dt,
                    KinematicState(state.position[trace_row], state.velocity[trace_row]),
                    active[trace_row],
                    {r: weights[r][trace_row] for r in RULES},
                    {r: vectors[r][trace_row] for r in RULES},
                )

        # Crash checks, once per frame.
        hit_obs = np.zeros_like(active)
        obstacle_d2: FloatArray | None = None  # for the swept obstacle check (points only)
        if cands is not None:
            if stacked is None:
                diff = state.position[:, :, None, :2] - cands.points[:, None, :, :]
                d2 = np.einsum("bnkd,bnkd->bnk", diff, diff).min(axis=-1)
                hit_obs = (d2 < cd * cd) & active
                obstacle_d2 = d2
            elif dims == 3:
                columns = stacked.take(live)
                hit_obs = column_collisions(columns, state.position, cd, spec.layout.height) & active
            else:
                hit_obs = stacked.take(live).collides(state.position, cd) & active
        hit_drone = np.zeros_like(active)
        if frame >= proc.drone_collisions_from_frame:
            hit_drone = drone_collisions(state.position, active, cd, dims) & ~hit_obs
            closest[live] = np.minimum(closest[live], min_separation(state.position, active, dims))
        crashed_obs[live] += hit_obs.sum(axis=1)
        crashed_drone[live] += hit_drone.sum(axis=1)
        checked = active
        active = active & ~hit_obs & ~hit_drone
        got_there = arrivals(state.position, active, target, spec.arrival_radius, dims)
        arrived[live] += got_there.sum(axis=1)
        active = active & ~got_there

        # Compactness: sampled over drones still flying; frames after the last is gone are not frames.
        flying = active.any(axis=1)
        comp = mean_pairwise_distance(state.position, active)
        comp_sum[live] += np.where(flying, comp, 0.0)
        comp_frames[live] += flying
        metrics.frame(
            live, frame, state.position, state.velocity, checked, active, got_there, comp, obstacle_d2,
            obstacle_points=cands.points if cands is not None else None,
            obstacle_all_points=cands.all_points if cands is not None else None,
            # the candidates hold every point this near a drone
            obstacle_radius=cands.radius - cands.margin if cands is not None else math.inf,
        )
        frames[live] = frame
        over = flying & (frame >= cap)
        capped[live] |= over
        done = ~flying | over
        if done.any():
            for row in live[done]:
                cf = int(comp_frames[row])
                extra = metrics.fields(int(row))
                if proc.compactness == "authors":
                    compactness = float(comp_sum[row] / cf) if cf else 0.0
                else:
                    compactness = extra["compactness_two_or_more"]
                results[int(idx[row])] = EpisodeResult(
                    index=int(idx[row]),
                    compactness=compactness,
                    crashed=int(crashed_obs[row] + crashed_drone[row]),
                    crashed_obstacle=int(crashed_obs[row]),
                    crashed_drone=int(crashed_drone[row]),
                    arrived=int(arrived[row]),
                    frames=int(frames[row]),
                    capped=bool(capped[row]),
                    min_separation=float(closest[row]),
                    guard_interventions=int(interventions[row]),
                    **extra,
                )
            if on_finished is not None:
                on_finished(int(done.sum()))
            keep = np.flatnonzero(~done)
            live = live[keep]
            state = state.take(keep)
            active = active[keep]
            metrics.keep(keep)
            if cands is not None:
                cands.keep(keep)
            if observed is not None:
                observed.keep(keep)
            if command_link is not None:
                command_link.keep(keep)

    trace = recorder.trace(spec.target) if recorder is not None else None
    return [results[int(e)] for e in idx], trace
