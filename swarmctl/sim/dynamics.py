"""Vehicle dynamics backends, chosen by name behind one ``step()`` contract.

This module owns how a velocity command turns into motion. Every backend is
vectorised over leading axes: ``position`` and ``velocity`` are (..., N, D), D = 2 or
3, so one call steps many episodes (the experiments) or one swarm (the SITL).

* ``ideal``: the paper's kinematics. ``order="move_first"`` (default) moves with the
  current velocity and then takes the command as the new velocity, which is the
  authors' adaptive-scheme update (position += velocity, then velocity = law);
  ``order="command_first"`` takes the command and then moves with it, the authors'
  conventional-scheme update. Both produce the same trajectory shifted by half an
  update; they differ only in where crash checks land.
* ``multicopter``: first-order velocity tracking with time constant ``tau`` and an
  acceleration limit, SI units (m, m/s, m/s^2, s). The tracking is relative to the
  air mass: with a wind the ground velocity settles at command + wind (no wind
  rejection, a deliberately pessimistic autopilot), unless ``wind_rejection_s`` > 0:
  then the velocity loop's integrator takes the wind out with that time constant, as
  the bundled SITL's does (``sitl_sim`` ``SimConfig.wind_rejection_s``, after PX4's
  velocity-loop integrator), and a steady wind is rejected: the ground velocity
  settles at the command. The integrator travels in ``KinematicState.wind_rejected``.

Sequential (one vehicle after another) updates are done by the caller: compute one
vehicle's command with the others' newest state and step with ``moving`` selecting
that vehicle. ``moving`` also freezes vehicles that crashed or arrived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from swarmctl.errors import ParamsError

__all__ = [
    "BACKENDS",
    "DynamicsBackend",
    "IdealDynamics",
    "KinematicState",
    "MulticopterDynamics",
    "make_dynamics",
]

FloatArray = NDArray[np.float64]
UpdateOrder = Literal["move_first", "command_first"]


@dataclass
class KinematicState:
    """Positions and velocities of N vehicles, (..., N, D).

    ``wind_rejected``: the wind each vehicle's velocity loop has integrated away so far
    ((..., N, D), or None for none yet), kept by a wind-rejecting multicopter.
    """

    position: FloatArray
    velocity: FloatArray
    wind_rejected: FloatArray | None = None

    def copy(self) -> KinematicState:
        held = None if self.wind_rejected is None else self.wind_rejected.copy()
        return KinematicState(self.position.copy(), self.velocity.copy(), held)

    def take(self, rows: ArrayLike) -> KinematicState:
        """The state of the given rows of the first axis (episodes of a batch)."""
        idx = np.asarray(rows)
        held = None if self.wind_rejected is None else self.wind_rejected[idx]
        return KinematicState(self.position[idx], self.velocity[idx], held)


class DynamicsBackend(Protocol):
    """The one contract every backend honours."""

    @property
    def name(self) -> str:
        """The backend's registry name."""
        ...

    def step(
        self,
        state: KinematicState,
        velocity_command: ArrayLike,
        dt_s: float,
        wind_m_s: ArrayLike | None = None,
        moving: ArrayLike | None = None,
    ) -> KinematicState:
        """Advance by ``dt_s``; returns a new state (the input is not modified).

        ``velocity_command`` (..., N, D); ``wind_m_s`` broadcastable to it; ``moving``
        (..., N) bool, vehicles where it is False keep their state unchanged.
        """
        ...


def _prepare(
    state: KinematicState,
    velocity_command: ArrayLike,
    dt_s: float,
    wind_m_s: ArrayLike | None,
    moving: ArrayLike | None,
) -> tuple[FloatArray, FloatArray | None, NDArray[np.bool_] | None]:
    cmd = np.asarray(velocity_command, dtype=np.float64)
    if cmd.shape != state.velocity.shape:
        cmd = np.broadcast_to(cmd, state.velocity.shape)
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ParamsError(f"dt_s must be > 0, got {dt_s}")
    wind = None if wind_m_s is None else np.asarray(wind_m_s, dtype=np.float64)
    mask = None if moving is None else np.asarray(moving, dtype=bool)[..., None]
    return cmd, wind, mask


def _select(
    mask: NDArray[np.bool_] | None, new: FloatArray, old: FloatArray
) -> FloatArray:
    if mask is None:
        return new
    out: FloatArray = np.where(mask, new, old)
    return out


@dataclass(frozen=True)
class IdealDynamics:
    """The paper's kinematics: the velocity is the command, no lag, no limits beyond the law's."""

    order: UpdateOrder = "move_first"
    name: ClassVar[str] = "ideal"

    def __post_init__(self) -> None:
        if self.order not in ("move_first", "command_first"):
            raise ParamsError(f"order must be 'move_first' or 'command_first', got {self.order!r}")

    def step(
        self,
        state: KinematicState,
        velocity_command: ArrayLike,
        dt_s: float,
        wind_m_s: ArrayLike | None = None,
        moving: ArrayLike | None = None,
    ) -> KinematicState:
        cmd, wind, mask = _prepare(state, velocity_command, dt_s, wind_m_s, moving)
        # Wind simply drifts an ideal vehicle: ground velocity = command + wind.
        new_velocity = cmd if wind is None else cmd + wind
        moved_with = state.velocity if self.order == "move_first" else new_velocity
        new_position = state.position + moved_with * dt_s
        return KinematicState(
            _select(mask, new_position, state.position),
            _select(mask, np.array(new_velocity, dtype=np.float64), state.velocity),
        )


@dataclass(frozen=True)
class MulticopterDynamics:
    """First-order velocity tracking with an acceleration limit (SI units).

    The velocity relaxes toward the command (+ the wind not rejected) as exp(-dt/tau),
    exactly for any dt; the change per step is then limited to ``max_accel_m_s2 * dt``
    in norm. The position integrates the mean of the old and new velocity (trapezoid).

    ``wind_rejection_s`` > 0: the velocity loop's integrator follows the wind each
    vehicle feels with that time constant, w_r += (1 - exp(-dt/T)) (wind - w_r) each
    step before the step uses wind - w_r (the SITL's ``_unrejected_wind``), so a steady
    wind is rejected (exp(-t/T) of it left after t) and a gust mostly is not. Vehicles
    that do not move keep their integrator. 0 (default): no rejection, bit for bit the
    backend without the option.
    """

    time_constant_s: float = 0.5
    max_accel_m_s2: float = 5.0
    wind_rejection_s: float = 0.0
    name: ClassVar[str] = "multicopter"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_constant_s) and self.time_constant_s > 0.0):
            raise ParamsError(f"time_constant_s must be > 0, got {self.time_constant_s}")
        if not self.max_accel_m_s2 > 0.0:
            raise ParamsError(f"max_accel_m_s2 must be > 0, got {self.max_accel_m_s2}")
        if not (math.isfinite(self.wind_rejection_s) and self.wind_rejection_s >= 0.0):
            raise ParamsError(f"wind_rejection_s must be >= 0, got {self.wind_rejection_s}")

    def unrejected_wind(
        self, state: KinematicState, wind_m_s: ArrayLike | None, dt_s: float
    ) -> tuple[FloatArray | None, FloatArray | None]:
        """(the wind the next step moves the vehicles with, the integrator after it).

        Without rejection: the wind as given and no integrator.
        """
        if wind_m_s is None:
            return None, state.wind_rejected
        wind = np.asarray(wind_m_s, dtype=np.float64)
        if self.wind_rejection_s <= 0.0:
            return wind, None
        k = 1.0 - math.exp(-dt_s / self.wind_rejection_s)
        held = np.zeros_like(state.velocity) if state.wind_rejected is None else state.wind_rejected
        held = held + k * (wind - held)
        out: FloatArray = wind - held
        return out, held

    def step(
        self,
        state: KinematicState,
        velocity_command: ArrayLike,
        dt_s: float,
        wind_m_s: ArrayLike | None = None,
        moving: ArrayLike | None = None,
    ) -> KinematicState:
        cmd, wind, mask = _prepare(state, velocity_command, dt_s, wind_m_s, moving)
        held: FloatArray | None = None
        if wind is not None and self.wind_rejection_s > 0.0:
            wind, new_held = self.unrejected_wind(state, wind, dt_s)
            assert new_held is not None
            old_held = np.zeros_like(new_held) if state.wind_rejected is None else state.wind_rejected
            held = _select(mask, new_held, old_held)
        else:
            held = state.wind_rejected
        goal = cmd if wind is None else cmd + wind
        v = state.velocity
        relaxed = goal + (v - goal) * math.exp(-dt_s / self.time_constant_s)
        dv = relaxed - v
        max_dv = self.max_accel_m_s2 * dt_s
        norm = np.linalg.norm(dv, axis=-1, keepdims=True)
        scale = np.minimum(1.0, max_dv / np.maximum(norm, 1e-300))
        new_velocity = v + dv * scale
        new_position = state.position + 0.5 * (v + new_velocity) * dt_s
        return KinematicState(
            _select(mask, new_position, state.position),
            _select(mask, new_velocity, state.velocity),
            held,
        )


BACKENDS: dict[str, type[IdealDynamics] | type[MulticopterDynamics]] = {
    "ideal": IdealDynamics,
    "multicopter": MulticopterDynamics,
}


def make_dynamics(name: str, **options: Any) -> DynamicsBackend:
    """Build a backend by name (``ideal`` or ``multicopter``) with its keyword options."""
    cls = BACKENDS.get(name)
    if cls is None:
        raise ParamsError(f"unknown dynamics backend {name!r}; choose one of {sorted(BACKENDS)}")
    try:
        backend: DynamicsBackend = cls(**options)
    except TypeError as err:
        raise ParamsError(f"dynamics {name!r}: {err}") from None
    return backend
