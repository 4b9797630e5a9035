"""Parameters of the flocking law: the paper's Table 1, presets, and validation.

Lengths are in whatever unit the caller uses (paper "units", or metres for real
flights); speeds in that unit per step (paper) or per second (metres). The
transformation factors T_s and T_a (eqs. 8-10) make the adaptive weights
independent of the unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Literal

from swarmctl.errors import ParamsError

__all__ = ["RULES", "FixedWeights", "FlockParams", "Repulsion"]

RULES: tuple[str, ...] = ("separation", "avoidance", "migration", "alignment", "cohesion")

Repulsion = Literal["unit", "raw"]


@dataclass(frozen=True)
class FixedWeights:
    """The conventional scheme's constant weights {w_se : w_av : w_mi : w_al : w_co}."""

    separation: float = 5.2
    avoidance: float = 5.2
    migration: float = 2.0
    alignment: float = 1.0
    cohesion: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ParamsError(f"fixed_weights.{f.name}: must be a finite number >= 0, got {value!r}")

    def as_dict(self) -> dict[str, float]:
        return {r: float(getattr(self, r)) for r in RULES}


@dataclass(frozen=True)
class FlockParams:
    """Every parameter of the adaptive-weight law and of the fixed-weight baseline.

    Attributes:
        perception_radius: r_p, neighbours for migration/alignment/cohesion and m (paper: 50).
        separation_range: c_s, neighbours closer than this repel (paper: 40).
        avoidance_range: c_a, obstacle points closer than this repel (paper: 40).
        ideal_neighbours: M, the hexagon's six (paper: 6).
        d_min: the distance at which separation/avoidance must out-vote the rest
            (paper suggests 0.4 c = 16).
        max_speed: speed limit applied after summing (paper: 1.2 units/step).
        min_speed: optional lower speed limit (the authors' code: 1.0); None = none.
        min_speed_reset: speed given to a vehicle below ``min_speed`` (the authors' code: 1.1);
            None = ``min_speed``.
        fixed_weights: the conventional scheme's weights (paper's tuned set {5.2:5.2:2:1:1}).
        separation_factor: multiplier of separation's max impact; None = T_s (the paper).
        avoidance_factor: multiplier of avoidance's max impact; None = T_a (the paper).
        conventional_repulsion: how the conventional scheme sums repulsions before
            normalising: "unit" (plain unit vectors, the paper) or "raw" (raw offsets,
            the authors' code).
    """

    perception_radius: float = 50.0
    separation_range: float = 40.0
    avoidance_range: float = 40.0
    ideal_neighbours: float = 6.0
    d_min: float = 16.0
    max_speed: float = 1.2
    min_speed: float | None = None
    min_speed_reset: float | None = None
    fixed_weights: FixedWeights = field(default_factory=FixedWeights)
    separation_factor: float | None = None
    avoidance_factor: float | None = None
    conventional_repulsion: Repulsion = "unit"

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ParamsError(f"{name}: must be a finite number > 0, got {value!r}")

        for name in ("perception_radius", "separation_range", "avoidance_range",
                     "ideal_neighbours", "d_min", "max_speed"):
            positive(name)
        smallest = min(self.separation_range, self.avoidance_range)
        if self.d_min >= smallest:
            raise ParamsError(
                f"d_min: must be smaller than separation_range and avoidance_range ({smallest:g}), "
                f"got {self.d_min:g}"
            )
        if self.min_speed is not None:
            positive("min_speed")
            if self.min_speed > self.max_speed:
                raise ParamsError(
                    f"min_speed: must not exceed max_speed ({self.max_speed:g}), got {self.min_speed:g}"
                )
        if self.min_speed_reset is not None:
            positive("min_speed_reset")
        for name in ("separation_factor", "avoidance_factor"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ParamsError(f"{name}: must be a finite number >= 0 or None, got {value!r}")
        if self.conventional_repulsion not in ("unit", "raw"):
            raise ParamsError(
                f"conventional_repulsion: must be 'unit' or 'raw', got {self.conventional_repulsion!r}"
            )
        if not isinstance(self.fixed_weights, FixedWeights):
            raise ParamsError("fixed_weights: must be a FixedWeights")

    # --- derived ---------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """T_s = 4M / (c_s - d_min^2 / c_s), eq. 9."""
        c = self.separation_range
        return 4.0 * self.ideal_neighbours / (c - self.d_min**2 / c)

    @property
    def t_a(self) -> float:
        """T_a = 4M / (c_a - d_min^2 / c_a), eq. 10."""
        c = self.avoidance_range
        return 4.0 * self.ideal_neighbours / (c - self.d_min**2 / c)

    @property
    def separation_gain(self) -> float:
        """What multiplies separation's max impact: T_s unless overridden."""
        return self.t_s if self.separation_factor is None else self.separation_factor

    @property
    def avoidance_gain(self) -> float:
        """What multiplies avoidance's max impact: T_a unless overridden."""
        return self.t_a if self.avoidance_factor is None else self.avoidance_factor

    # --- presets ---------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> FlockParams:
        """Table 1 of the paper, in paper units, exactly as the paper states the law."""
        return cls()

    @classmethod
    def authors_code(cls) -> FlockParams:
        """The authors' published simulation (reproduction.md), not the paper's text.

        Separation weight = max impact (T_s computed but not applied), avoidance
        weight = 0.7 x max impact, minimum speed 1.0 (reset to 1.1), conventional
        weights {4.8:4.8:2:1:1} summing raw offsets.
        """
        return cls(
            min_speed=1.0,
            min_speed_reset=1.1,
            separation_factor=1.0,
            avoidance_factor=0.7,
            fixed_weights=FixedWeights(separation=4.8, avoidance=4.8),
            conventional_repulsion="raw",
        )

    @classmethod
    def with_d_min_ratio(cls, ratio: float = 0.4, **kwargs: object) -> FlockParams:
        """Build params with d_min = ratio x min(separation_range, avoidance_range)."""
        if not (0.0 < ratio < 1.0):
            raise ParamsError(f"d_min ratio: must be in (0, 1), got {ratio!r}")
        c_s = float(kwargs.get("separation_range", cls.separation_range))  # type: ignore[arg-type]
        c_a = float(kwargs.get("avoidance_range", cls.avoidance_range))  # type: ignore[arg-type]
        return cls(**{**kwargs, "d_min": ratio * min(c_s, c_a)})  # type: ignore[arg-type]

    def scaled(self, k: float) -> FlockParams:
        """The same law for lengths scaled by k (speeds unchanged)."""
        if not (math.isfinite(k) and k > 0):
            raise ParamsError(f"scale: must be a finite number > 0, got {k!r}")
        return replace(
            self,
            perception_radius=self.perception_radius * k,
            separation_range=self.separation_range * k,
            avoidance_range=self.avoidance_range * k,
            d_min=self.d_min * k,
            separation_factor=None if self.separation_factor is None else self.separation_factor / k,
            avoidance_factor=None if self.avoidance_factor is None else self.avoidance_factor / k,
        )
