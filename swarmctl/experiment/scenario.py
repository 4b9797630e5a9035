"""Seeded episode set-up: each episode's start positions and obstacle field.

This module owns pairing: episode ``k`` of a run seeded ``s`` draws its starts and
its layout from ``SeedSequence([s, k])`` alone, never from the scheme, the weight or
the worker it runs on, so the adaptive and the conventional scheme (and every
weight of a sweep) fly identical episodes, in any order, on any executor.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from swarmctl.experiment.spec import ExperimentSpec, LayoutSpec, place_shape
from swarmctl.obstacles import Diamond, PointSet, Shape, parse_obstacles
from swarmctl.sim.world import ObstacleField, paper_layout, random_starts

__all__ = ["episode_rngs", "episode_setup", "make_layout"]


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


def episode_setup(spec: ExperimentSpec, episode: int) -> tuple[NDArray[np.float64], ObstacleField]:
    """(starts (N, 2), obstacle field) of episode ``episode`` of ``spec``."""
    start_rng, layout_rng = episode_rngs(spec.seed, episode)
    starts = random_starts(start_rng, spec.drones, spec.start_region)
    return starts, make_layout(spec.layout, layout_rng)
