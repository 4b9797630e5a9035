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
    """The velocity setpoints sent over the last ``horizon_s``: times (non-decreasing) and
    NED m/s commands per vehicle, NaN where a vehicle was not sent one."""

    def __init__(self, n: int, period_s: float, horizon_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ParamsError(f"CommandHistory.period_s must be finite and > 0, got {period_s!r}")
        if not (math.isfinite(horizon_s) and horizon_s >= 0.0):
            raise ParamsError(f"CommandHistory.horizon_s must be finite and >= 0, got {horizon_s!r}")
        self.size = math.ceil(horizon_s / period_s) + 2
        # A ring written twice over (slot k and k + size), so that the last ``size`` records
        # are one contiguous, time-ordered slice: [next, next + size). One (2 size, N) array
        # per NED axis, so the differences below run on contiguous rows.
        self._time_s = np.full(2 * self.size, -np.inf)
        self._axes = np.full((3, 2 * self.size, n), np.nan)
        self._next = 0
        self.count = 0

    @property
    def time_s(self) -> FloatArray:
        """(size,) the times of the records kept, oldest first; -inf for slots never written."""
        return self._time_s[self._next:self._next + self.size]

    @property
    def commands_ned_m_s(self) -> FloatArray:
        """(size, N, 3) the commands of the records kept, oldest first (a copy)."""
        return np.ascontiguousarray(np.moveaxis(self._axes[:, self._next:self._next + self.size], 0, -1))

    def record(self, time_s: float, commands_ned_m_s: FloatArray, sent: BoolArray) -> None:
        """What was sent at ``time_s``: ``commands_ned_m_s`` (N, 3) for the vehicles where ``sent``.

        Raises ValueError if ``time_s`` is before the last one recorded (one clock, forwards)."""
        k, size = self._next, self.size
        last = self._time_s[k + size - 1]
        if time_s < last:
            raise ValueError(f"CommandHistory.record: time {time_s!r} s is before the last one, "
                             f"{float(last)!r} s")
        self._time_s[k] = self._time_s[k + size] = time_s
        for axis in range(3):
            row = np.where(sent, commands_ned_m_s[:, axis], np.nan)
            self._axes[axis, k] = row
            self._axes[axis, k + size] = row
        self._next = (k + 1) % size
        self.count = min(self.count + 1, size)

    def max_difference_m_s(
        self, since_s: FloatArray, until_s: FloatArray, velocity_ned_m_s: FloatArray
    ) -> FloatArray:
        """Per vehicle, max |c - v| over the commands sent in [since_s, until_s] (N,); inf if unknown.

        Unknown: a vehicle not sent a command at every recorded tick of its window, or a
        window reaching back before the history starts.
        """
        k = self._next
        times = self._time_s[k:k + self.size]  # oldest first
        # The oldest command kept (unused slots hold -inf and come first).
        oldest = float(times[self.size - self.count]) if self.count else math.inf
        # Only the rows some vehicle's window reaches (a second or two of a longer history).
        lo = int(np.searchsorted(times, since_s.min(), side="left"))
        hi = int(np.searchsorted(times, until_s.max(), side="right"))
        t = times[lo:hi, None]  # (R, 1)
        inside = (t >= since_s) & (t <= until_s)  # (R, N)
        dn = self._axes[0, k + lo:k + hi] - velocity_ned_m_s[:, 0]
        de = self._axes[1, k + lo:k + hi] - velocity_ned_m_s[:, 1]
        dd = self._axes[2, k + lo:k + hi] - velocity_ned_m_s[:, 2]
        square = dn * dn
        square += de * de
        square += dd * dd  # NaN where not sent
        # NaN propagates through the max: a gap in the window is unknown. sqrt is monotonic,
        # so the root of the largest square is the largest norm.
        out: FloatArray = np.sqrt(np.where(inside, square, 0.0).max(axis=0, initial=0.0))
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
