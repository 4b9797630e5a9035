"""Seeded episode set-up: each episode's start positions and obstacle field.

This module owns pairing: episode ``k`` of a run seeded ``s`` draws its starts and
its layout from ``SeedSequence([s, k])`` alone, never from the scheme, the weight or
the worker it runs on, so the adaptive and the conventional scheme (and every
weight of a sweep) fly identical episodes, in any order, on any executor.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import MissionError
from swarmctl.experiment.spec import ExperimentSpec, LayoutSpec, place_shape
from swarmctl.obstacles import Diamond, PointSet, Shape, parse_obstacles
from swarmctl.sim.world import ObstacleField, paper_layout, random_starts

__all__ = ["episode_rngs", "episode_setup", "make_layout", "spaced_starts"]

START_DRAWS_PER_DRONE = 10_000  # candidate starts drawn per drone before a spacing is given up
_BLOCK = 64  # candidates drawn at a time


def episode_rngs(seed: int, episode: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for (starts, layout) of one episode."""
    starts, layout = np.random.SeedSequence([seed, episode]).spawn(2)
    return np.random.default_rng(starts), np.random.default_rng(layout)


def make_layout(spec: LayoutSpec, rng: np.random.Generator) -> ObstacleField:
    """One episode's obstacle field from its layout spec."""
    if spec.generator == "none":
        return ObstacleField.empty()
    if spec.generator == "paper":
        lx0, ly0, lx1, ly1 = (round(v) for v in spec.region)
        field = paper_layout(rng, spec.count, (lx0, lx1), (ly0, ly1), spec.walls)
        if spec.scale == 1.0 and spec.collide_with == "points":
            return field
        # The same layout in other length units (the region stays in paper units).
        k = spec.scale
        shapes: list[Shape] = [
            Diamond((s.left[0] * k, s.left[1] * k), s.half_diagonal * k)
            if isinstance(s, Diamond)
            else PointSet(np.asarray(s.boundary_points(1.0)) * k)
            for s in field.shapes
        ]
        return ObstacleField.from_shapes(shapes, collide_with=spec.collide_with, points=field.points * k)
    if spec.generator == "fixed":
        shapes = parse_obstacles(list(spec.shapes), "world.obstacles.shapes")
    else:
        x0, y0, x1, y1 = spec.region
        xs = rng.uniform(x0, x1, size=spec.count)
        ys = rng.uniform(y0, y1, size=spec.count)
        shapes = [
            place_shape(spec.shape, float(x), float(y), "world.obstacles.shape", None)
            for x, y in zip(xs, ys, strict=True)
        ]
    return ObstacleField.from_shapes(shapes, spacing=spec.spacing, collide_with=spec.collide_with)


def spaced_starts(
    rng: np.random.Generator,
    count: int,
    region: tuple[float, float, float, float],
    spacing: float,
    episode: int | None = None,
    altitude: tuple[float, float] | None = None,
) -> NDArray[np.float64]:
    """``count`` starts in the box, every two at least ``spacing`` apart; (count, 2).

    Rejection sampling (dart throwing): drone after drone, candidates uniform in the
    box, the first one at least ``spacing`` from every start placed so far is kept.
    With ``altitude`` (min_z, max_z) the box is 3-D and the starts (count, 3) (each
    block of candidates draws x, then y, then z).
    Deterministic in ``rng``. MissionError naming ``swarm.start_min_spacing_m`` if a
    drone finds no place in ``START_DRAWS_PER_DRONE`` candidates.
    """
    x0, y0, x1, y1 = region
    out = np.empty((count, 2 if altitude is None else 3))
    placed = 0
    s2 = spacing * spacing
    while placed < count:
        for _ in range(0, START_DRAWS_PER_DRONE, _BLOCK):
            axes = [rng.uniform(x0, x1, size=_BLOCK), rng.uniform(y0, y1, size=_BLOCK)]
            if altitude is not None:
                axes.append(rng.uniform(altitude[0], altitude[1], size=_BLOCK))
            cand = np.column_stack(axes)
            d = cand[:, None, :] - out[None, :placed, :]
            ok = np.flatnonzero(np.einsum("kjd,kjd->kj", d, d).min(axis=1, initial=np.inf) >= s2)
            if ok.size:
                out[placed] = cand[ok[0]]
                placed += 1
                break
        else:
            where = "" if episode is None else f"episode {episode}: "
            raise MissionError(
                "swarm.start_min_spacing_m",
                f"{where}found no place for drone {placed + 1} of {count} at least {spacing:g} from "
                f"the others in {START_DRAWS_PER_DRONE} random draws; lower it or enlarge swarm.start_region",
            )
    return out


def episode_setup(spec: ExperimentSpec, episode: int) -> tuple[NDArray[np.float64], ObstacleField]:
    """(starts (N, 2), or (N, 3) in 3-D, obstacle field) of episode ``episode`` of ``spec``.

    With ``start_min_spacing`` > 0 the starts are drawn by :func:`spaced_starts` from
    the same generator (uniform starts, bit for bit as before, without it). In 3-D the
    uniform starts draw their altitudes (uniform in ``start_altitude``) after x and y;
    the field is the 2-D footprints of the columns (the layout draws as in 2-D).
    """
    start_rng, layout_rng = episode_rngs(spec.seed, episode)
    altitude = spec.start_altitude if spec.dimensions == 3 else None
    if spec.start_min_spacing > 0.0:
        starts = spaced_starts(
            start_rng, spec.drones, spec.start_region, spec.start_min_spacing, episode, altitude
        )
    else:
        starts = random_starts(start_rng, spec.drones, spec.start_region)
        if altitude is not None:
            z = start_rng.uniform(altitude[0], altitude[1], size=spec.drones)
            starts = np.column_stack([starts, z])
    return starts, make_layout(spec.layout, layout_rng)
