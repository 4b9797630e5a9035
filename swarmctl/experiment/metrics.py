"""Episode measures and their summaries: flock compactness (eq. 13), crashes, intervals.

This module owns the arithmetic of scoring: the per-frame mean pairwise distance
of the drones still flying, and the summary of many episodes (mean with a
Student-t 95% confidence interval, totals, counts of capped episodes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

__all__ = ["EpisodeResult", "Summary", "mean_pairwise_distance", "paired_difference", "summarize"]


def mean_pairwise_distance(positions: ArrayLike, active: ArrayLike) -> NDArray[np.float64]:
    """Mean Euclidean distance over pairs of active vehicles, (..., N, D) -> (...).

    0 where fewer than two vehicles are active (the paper's convention).
    """
    pos = np.asarray(positions, dtype=np.float64)
    act = np.asarray(active, dtype=bool)
    n = pos.shape[-2]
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


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's figures.

    ``compactness``: mean over the episode's frames of the frame's mean pairwise
    distance; ``crashed`` = ``crashed_obstacle`` + ``crashed_drone`` (a drone that hit
    both counts once, as an obstacle crash); ``capped``: the frame cap ended it.
    ``min_separation``: the smallest true distance between two flying drones at the
    crash checks from ``drone_collisions_from_frame`` on (inf if no pair was checked;
    null in JSON); ``guard_interventions``: drone-updates the guard changed a command.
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

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["min_separation"] = _finite_or_none(self.min_separation)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeResult:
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
        )


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _float_or_inf(value: Any) -> float:
    """JSON null (or a file from before the field existed) is inf: no pair was checked."""
    if value is None:
        return math.inf
    v = float(value)
    return math.inf if math.isnan(v) else v


@dataclass(frozen=True)
class Summary:
    """Figures over the counted episodes (all, or only uncapped ones) plus totals over all.

    Over every episode: ``crashed_drone_all`` (drone-drone crashes), ``min_separation``
    (the smallest episode minimum; inf if none), ``min_separation_mean`` (their mean)
    and ``guard_interventions``.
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

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["compactness_ci95"] = list(self.compactness_ci95)
        d["min_separation"] = _finite_or_none(self.min_separation)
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
        )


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
    mean and of ``crashed``/``arrived`` (as the authors' result files did), but still
    counted in ``capped``, ``crashed_all`` and ``arrived_all``."""
    counted = [r for r in results if not (exclude_capped and r.capped)]
    comp = np.array([r.compactness for r in counted], dtype=np.float64)
    mean, sd, ci = _mean_ci(comp)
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
    )


def paired_difference(
    a: Sequence[EpisodeResult], b: Sequence[EpisodeResult], exclude_capped: bool
) -> tuple[int, float, tuple[float, float]]:
    """Mean of (a - b) compactness over episodes present in both (paired by index).

    Returns (pairs, mean difference, 95% CI); pairs with a capped side are dropped
    when ``exclude_capped``.
    """
    bi = {r.index: r for r in b}
    diffs = [
        ra.compactness - bi[ra.index].compactness
        for ra in a
        if ra.index in bi and not (exclude_capped and (ra.capped or bi[ra.index].capped))
    ]
    arr = np.array(diffs, dtype=np.float64)
    mean, _, ci = _mean_ci(arr)
    return int(arr.size), mean, ci
