"""The fleet's ground truth and guidance as (N, 3) arrays, shared by physics and autopilots.

Owns the arrays, and the vectorised guidance law that turns each vehicle's
current target (a velocity, a position, or a mix per axis) into a velocity
command for the dynamics backend. Autopilots write their own row; the world
step reads all rows at once. World frame: NED metres about the config's home,
ground at down = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Fleet"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Position-hold gain (1/s): a 1 m error asks for 1 m/s, like PX4's MPC_XY_P default of 0.95.
_POSITION_GAIN = 1.0


@dataclass
class Fleet:
    n: int
    position_ned_m: FloatArray = field(init=False)
    velocity_ned_m_s: FloatArray = field(init=False)
    yaw_rad: FloatArray = field(init=False)
    # guidance: command = velocity_ff + gain * mask * (target - position), then limited
    target_ned_m: FloatArray = field(init=False)
    target_mask: FloatArray = field(init=False)
    velocity_ff_ned_m_s: FloatArray = field(init=False)
    horizontal_limit_m_s: FloatArray = field(init=False)
    vertical_limit_m_s: FloatArray = field(init=False)
    motors_on: BoolArray = field(init=False)
    crashed: BoolArray = field(init=False)
    last_command_ned_m_s: FloatArray = field(init=False)
    # An acceleration setpoint drives velocity_ff on (NaN: none, per axis); yaw follows a
    # target heading or a rate (NaN: none), at most yaw_rate_limit.
    acceleration_ned_m_s2: FloatArray = field(init=False)
    yaw_target_rad: FloatArray = field(init=False)
    yaw_rate_rad_s: FloatArray = field(init=False)
    yaw_rate_limit_rad_s: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        n = self.n
        self.position_ned_m = np.zeros((n, 3))
        self.velocity_ned_m_s = np.zeros((n, 3))
        self.yaw_rad = np.zeros(n)
        self.target_ned_m = np.zeros((n, 3))
        self.target_mask = np.zeros((n, 3))
        self.velocity_ff_ned_m_s = np.zeros((n, 3))
        self.horizontal_limit_m_s = np.full(n, 5.0)
        self.vertical_limit_m_s = np.full(n, 3.0)
        self.motors_on = np.zeros(n, dtype=bool)
        self.crashed = np.zeros(n, dtype=bool)
        self.last_command_ned_m_s = np.zeros((n, 3))
        self.acceleration_ned_m_s2 = np.full((n, 3), np.nan)
        self.yaw_target_rad = np.full(n, np.nan)
        self.yaw_rate_rad_s = np.full(n, np.nan)
        self.yaw_rate_limit_rad_s = np.full(n, np.radians(60.0))

    @property
    def on_ground(self) -> BoolArray:
        ground: BoolArray = self.position_ned_m[:, 2] >= -0.05
        return ground

    def command(self) -> FloatArray:
        """Velocity commands (N, 3) for the dynamics; zero where motors are off."""
        cmd = self.velocity_ff_ned_m_s + _POSITION_GAIN * self.target_mask * (
            self.target_ned_m - self.position_ned_m
        )
        h = np.hypot(cmd[:, 0], cmd[:, 1])
        scale = np.minimum(1.0, self.horizontal_limit_m_s / np.maximum(h, 1e-9))
        cmd[:, 0] *= scale
        cmd[:, 1] *= scale
        cmd[:, 2] = np.clip(cmd[:, 2], -self.vertical_limit_m_s, self.vertical_limit_m_s)
        # Motors off in the air: it falls (a crude free fall, capped by drag).
        off = ~self.motors_on
        cmd[off] = (0.0, 0.0, 10.0)
        self.last_command_ned_m_s = cmd
        return cmd

    def advance(self, dt_s: float) -> None:
        """Guidance that runs between steps: acceleration setpoints and yaw."""
        acc = self.acceleration_ned_m_s2
        driving = np.isfinite(acc)
        if driving.any():
            self.velocity_ff_ned_m_s[driving] += acc[driving] * dt_s
            rows = driving.any(axis=1)
            v = self.velocity_ff_ned_m_s[rows]
            h = np.hypot(v[:, 0], v[:, 1])
            scale = np.minimum(1.0, self.horizontal_limit_m_s[rows] / np.maximum(h, 1e-9))
            v[:, :2] *= scale[:, None]
            v[:, 2] = np.clip(v[:, 2], -self.vertical_limit_m_s[rows], self.vertical_limit_m_s[rows])
            self.velocity_ff_ned_m_s[rows] = v
        step = self.yaw_rate_limit_rad_s * dt_s
        rate = self.yaw_rate_rad_s
        turning = np.isfinite(rate)
        if turning.any():
            self.yaw_rad[turning] += np.clip(rate[turning] * dt_s, -step[turning], step[turning])
        aiming = np.isfinite(self.yaw_target_rad) & ~turning
        if aiming.any():
            err = (self.yaw_target_rad[aiming] - self.yaw_rad[aiming] + np.pi) % (2 * np.pi) - np.pi
            self.yaw_rad[aiming] += np.clip(err, -step[aiming], step[aiming])
        if turning.any() or aiming.any():
            self.yaw_rad[:] = (self.yaw_rad + np.pi) % (2 * np.pi) - np.pi

    def _no_setpoint_motion(self, i: int) -> None:
        self.acceleration_ned_m_s2[i] = np.nan
        self.yaw_rate_rad_s[i] = np.nan
        self.yaw_target_rad[i] = np.nan

    def hold_here(self, i: int) -> None:
        self.target_ned_m[i] = self.position_ned_m[i]
        self.target_mask[i] = 1.0
        self.velocity_ff_ned_m_s[i] = 0.0
        self._no_setpoint_motion(i)

    def set_position(self, i: int, target_ned_m: FloatArray, velocity_ff: FloatArray | None = None) -> None:
        self.target_ned_m[i] = target_ned_m
        self.target_mask[i] = 1.0
        self.velocity_ff_ned_m_s[i] = 0.0 if velocity_ff is None else velocity_ff
        self._no_setpoint_motion(i)
