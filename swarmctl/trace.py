"""The per-tick trace format: one flight or one episode, states and per-rule terms.

Written by fast-time experiments and by the flight recorder of ``swarmctl fly``,
read by ``swarmctl plot``. Stored as a compressed ``.npz`` with the keys below so
that any numpy user can read it without swarmctl.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import UserError

__all__ = ["RULES", "Trace"]

RULES: tuple[str, ...] = ("separation", "avoidance", "migration", "alignment", "cohesion")
_FORMAT_VERSION = 1


@dataclass
class Trace:
    """Arrays over T ticks and N vehicles in D dimensions (2 or 3)."""

    time_s: NDArray[np.float64]                      # (T,)
    position: NDArray[np.float64]                    # (T, N, D)
    velocity: NDArray[np.float64]                    # (T, N, D)
    active: NDArray[np.bool_]                        # (T, N)
    weights: dict[str, NDArray[np.float64]]          # rule -> (T, N)
    vectors: dict[str, NDArray[np.float64]]          # rule -> (T, N, D)
    target: NDArray[np.float64]                      # (T, D), NaN when there is none
    obstacle_points: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 2))
    )                                                # (K, 2)
    vehicle_ids: tuple[str, ...] = ()
    units: str = "m"                                 # "m" or "unit" (paper units)

    def __post_init__(self) -> None:
        t = self.time_s.shape[0]
        if self.position.ndim != 3 or self.position.shape[0] != t:
            raise ValueError(f"position must be (T, N, D) with T={t}, got {self.position.shape}")
        n = self.position.shape[1]
        if not self.vehicle_ids:
            self.vehicle_ids = tuple(str(i) for i in range(n))
        if len(self.vehicle_ids) != n:
            raise ValueError(f"vehicle_ids has {len(self.vehicle_ids)} names for {n} vehicles")
        missing = [r for r in RULES if r not in self.weights or r not in self.vectors]
        if missing:
            raise ValueError(f"trace lacks rules {missing}")

    @property
    def ticks(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def vehicles(self) -> int:
        return int(self.position.shape[1])

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        arrays: dict[str, NDArray[np.generic]] = {
            "format_version": np.array(_FORMAT_VERSION),
            "time_s": self.time_s,
            "position": self.position,
            "velocity": self.velocity,
            "active": self.active,
            "target": self.target,
            "obstacle_points": self.obstacle_points,
            "vehicle_ids": np.array(self.vehicle_ids, dtype=str),
            "units": np.array(self.units),
        }
        for r in RULES:
            arrays[f"weight_{r}"] = self.weights[r]
            arrays[f"vector_{r}"] = self.vectors[r]
        with p.open("wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        p = Path(path)
        try:
            data = np.load(p, allow_pickle=False)
        except FileNotFoundError as err:
            raise UserError(f"{p}: no such trace file") from err
        except (OSError, ValueError) as err:
            raise UserError(f"{p}: not a swarmctl trace (.npz): {err}") from err
        with data:
            try:
                return cls(
                    time_s=data["time_s"],
                    position=data["position"],
                    velocity=data["velocity"],
                    active=data["active"].astype(bool),
                    weights={r: data[f"weight_{r}"] for r in RULES},
                    vectors={r: data[f"vector_{r}"] for r in RULES},
                    target=data["target"],
                    obstacle_points=data["obstacle_points"],
                    vehicle_ids=tuple(str(s) for s in data["vehicle_ids"]),
                    units=str(data["units"]),
                )
            except KeyError as err:
                raise UserError(f"{p}: trace lacks array {err}") from err
            except ValueError as err:
                raise UserError(f"{p}: inconsistent trace: {err}") from err
