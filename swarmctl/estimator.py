"""Where each vehicle is now, and when a setpoint sent now acts: the controller's estimator.

Pure numpy, no clock of its own: the caller gives each sample's age, each vehicle's
command delay and the commands it sent (a :class:`CommandHistory`).

Prediction is constant velocity: a sample ``(p, v)`` that is ``age`` old puts the
vehicle at ``p + v age`` now and at ``p + v (age + delay)`` when a setpoint sent now
acts. The position uncertainty of the "now" estimate is

    position_error_m + |v| x clock error + deviation

where ``deviation`` bounds what the vehicle did differently from constant velocity
over the sample's age. It can never exceed ``a age^2 / 2`` (``max_accel_m_s2``, the
most the velocity loop accelerates or brakes with). When the controller knows the
commands the vehicle followed meanwhile, it is also at most ``age x max |c_k - v|``
over those commands: a velocity loop without overshoot keeps the velocity between
the sample's velocity and the setpoints it steers to, so the path leaves the
constant-velocity line no faster than that. A hovering vehicle told to hover has no
deviation at all; a flock at cruise, commanded close to its velocities, very little.
Commands that may have acted since the sample are those sent from one delay and
``reach_back_s`` (0.5 s: a few lost setpoints) before the sample was taken (so the
one then in force is among them) up to the fastest way out before now (half the
smallest TIMESYNC round trip: this assumes the link is about as fast each way). The
bound assumes no overshoot of the velocity loop; ``a age^2 / 2`` holds regardless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmctl.errors import ParamsError

__all__ = ["CommandHistory", "Estimate", "predict"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Estimate:
    """Where each vehicle is now and when a setpoint sent now acts (constant velocity).

    Assumes the velocity in the sample holds over the sample's age plus the command
    delay; ``uncertainty_m`` bounds the error of ``now_ned_m`` (module docstring).
    """

    age_s: FloatArray  # (N,) age of the newest position sample (TIMESYNC-mapped)
    delay_s: FloatArray  # (N,) a setpoint's way to the vehicle: one-way latency + period + response
    now_ned_m: FloatArray  # (N, 3) predicted to now
    effect_ned_m: FloatArray  # (N, 3) predicted to when the setpoint acts
    uncertainty_m: FloatArray  # (N,) position error of now_ned_m
    gnss_sigma_m: FloatArray  # (N,) the GNSS error each vehicle reports (1 sigma; 0: none reported)


class CommandHistory:
    """The velocity setpoints sent over the last ``horizon_s``: (time, (N, 3) NED m/s, NaN = not sent)."""

    def __init__(self, n: int, period_s: float, horizon_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ParamsError(f"CommandHistory.period_s must be finite and > 0, got {period_s!r}")
        if not (math.isfinite(horizon_s) and horizon_s >= 0.0):
            raise ParamsError(f"CommandHistory.horizon_s must be finite and >= 0, got {horizon_s!r}")
        self.size = math.ceil(horizon_s / period_s) + 2
        self.time_s = np.full(self.size, -np.inf)
        self.commands_ned_m_s = np.full((self.size, n, 3), np.nan)
        self._next = 0
        self.count = 0

    def record(self, time_s: float, commands_ned_m_s: FloatArray, sent: BoolArray) -> None:
        """What was sent at ``time_s``: ``commands_ned_m_s`` (N, 3) for the vehicles where ``sent``."""
        k = self._next
        self.time_s[k] = time_s
        self.commands_ned_m_s[k] = np.where(sent[:, None], commands_ned_m_s, np.nan)
        self._next = (k + 1) % self.size
        self.count = min(self.count + 1, self.size)

    def max_difference_m_s(
        self, since_s: FloatArray, until_s: FloatArray, velocity_ned_m_s: FloatArray
    ) -> FloatArray:
        """Per vehicle, max |c - v| over the commands sent in [since_s, until_s] (N,); inf if unknown.

        Unknown: a vehicle not sent a command at every recorded tick of its window, or a
        window reaching back before the history starts.
        """
        # Unused slots hold -inf: the oldest command kept is the smallest finite time.
        oldest = float(np.min(self.time_s, where=np.isfinite(self.time_s), initial=math.inf))
        # Only the rows some vehicle's window reaches (a second or two of a longer history).
        rows = np.flatnonzero((self.time_s >= since_s.min()) & (self.time_s <= until_s.max()))
        t = self.time_s[rows, None]  # (R, 1)
        inside = (t >= since_s[None, :]) & (t <= until_s[None, :])  # (R, N)
        diff = self.commands_ned_m_s[rows] - velocity_ned_m_s[None, :, :]
        norm = np.sqrt(np.einsum("hnd,hnd->hn", diff, diff))  # NaN where not sent
        norm = np.where(inside, norm, 0.0)
        out: FloatArray = norm.max(axis=0, initial=0.0)  # NaN propagates: a gap in the window is unknown
        # The command in force when the window opened was sent before it: it needs one more.
        return np.where(np.isnan(out) | (since_s <= oldest), np.inf, out)


def predict(
    position_ned_m: FloatArray,
    velocity_ned_m_s: FloatArray,
    age_s: FloatArray,
    delay_s: FloatArray,
    *,
    clock_error_s: FloatArray,
    position_error_m: float,
    max_accel_m_s2: float,
    history: CommandHistory | None = None,
    now_s: float = 0.0,
    fastest_way_out_s: FloatArray | None = None,
    gnss_sigma_m: FloatArray | None = None,
    reach_back_s: float = 0.5,
) -> Estimate:
    """Constant-velocity prediction with its uncertainty (module docstring).

    ``age_s`` (N,) is each sample's age, ``delay_s`` (N,) each setpoint's way to its
    vehicle, ``clock_error_s`` (N,) the error of the ages; with ``history`` (the
    commands sent, on the clock of ``now_s``) the deviation is bounded by them too,
    over the commands sent from ``delay_s + reach_back_s`` before the sample on (the one
    in force at the sample, even after a few lost ones) to ``fastest_way_out_s`` (N,)
    before now (the smallest one-way latency; default 0). ``gnss_sigma_m`` (N,), the
    GNSS error each vehicle reports, is passed through for the callers that count it.
    """
    age = np.asarray(age_s, dtype=np.float64)
    down = np.asarray(delay_s, dtype=np.float64)
    speed = np.sqrt(np.einsum("nd,nd->n", velocity_ned_m_s, velocity_ned_m_s))
    now_ned = position_ned_m + velocity_ned_m_s * age[:, None]
    effect = now_ned + velocity_ned_m_s * down[:, None]
    deviation = 0.5 * max_accel_m_s2 * age * age
    if history is not None and history.count:
        # The command in force at the sample was sent a way out (and any lost ones) before it.
        since = now_s - age - down - reach_back_s
        # Those sent within the fastest way out of now have not reached the vehicle yet.
        until = now_s - (np.zeros_like(age) if fastest_way_out_s is None else fastest_way_out_s)
        diff = history.max_difference_m_s(since, until, velocity_ned_m_s)
        with np.errstate(invalid="ignore"):  # 0 x inf: a fresh sample has no deviation
            bound = np.where(age > 0.0, age * diff, 0.0)
        deviation = np.minimum(deviation, bound)
    unc = position_error_m + speed * clock_error_s + deviation
    sigma = np.zeros_like(age) if gnss_sigma_m is None else np.asarray(gnss_sigma_m, dtype=np.float64)
    return Estimate(age, down, now_ned, effect, unc, sigma)
