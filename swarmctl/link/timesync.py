"""Each vehicle's clock mapped onto the controller's: TIMESYNC offsets, with an arrival-time fallback.

Pure arithmetic, no I/O: the network feeds it TIMESYNC answers and position
samples; it answers what controller time a vehicle timestamp stands for.

``offset_s`` is *controller clock minus vehicle boot clock*, so
``controller_time = vehicle_time + offset_s`` (the sign PX4's ``Timesync``
uses for "local minus remote", src/lib/timesync/Timesync.cpp).

**TIMESYNC** (mavlink.io "Time Synchronization Protocol", services/timesync.md):
the controller sends ``tc1 = 0, ts1 = its clock (ns)``; the vehicle answers
``tc1 = its boot clock (ns)`` with ``ts1`` echoed (PX4
src/modules/mavlink/mavlink_timesync.cpp: ``tc1 = hrt_absolute_time() * 1000``;
ArduPilot libraries/GCS_MAVLink/GCS_Common.cpp ``handle_timesync``: ``tc1`` = the
receive time in ns). The vehicle read its clock somewhere between ``ts1`` and the
answer's arrival, so every answer *bounds* the offset:
``ts1 - tc1 <= offset <= arrival - tc1``, an interval one round trip wide. The
estimate is the midpoint of the answer with the smallest round trip in a window
(a minimum filter: queueing only ever adds delay, so the fastest exchange is the
least distorted), moved into the intersection of every kept answer's bounds if
it lies outside. Answers whose bounds no longer overlap the newest answer's
(a vehicle reboot, a clock that runs at another rate) are dropped from the window.
Error: at most the half-width of the best answer's interval, exactly zero when
its two one-way delays were equal.

**Arrival fallback** (a vehicle that does not answer TIMESYNC): a sample cannot
arrive before it was taken, so ``arrival - vehicle_time >= offset`` for every
sample; the minimum over a window of recent samples is taken as the offset, i.e.
*the fastest-arriving sample is assumed to have had zero latency*. Ages are then
underestimated by the link's minimum one-way latency (a few ms on a LAN or
loopback, tens to hundreds of ms on a radio). With TIMESYNC answers the same
bound still caps the estimate, so no sample is ever dated after its arrival.

``time_boot_ms`` (uint32 ms) wraps after 2^32 ms (~49.7 days):
:class:`BootTimeUnwrapper` unwraps it and tells duplicates, out-of-order samples
and reboots apart; TIMESYNC's int64 ns clock does not wrap, so answers are
reduced to the unwrapped domain (modulo 2^32 ms) before they are compared.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Literal

__all__ = ["ARRIVAL", "TIMESYNC", "BootTimeUnwrapper", "TimesyncEstimator", "TimesyncSample"]

TIMESYNC: Literal["timesync"] = "timesync"
ARRIVAL: Literal["arrival"] = "arrival"
Source = Literal["timesync", "arrival"]

_WRAP_MS = 1 << 32
WRAP_S = _WRAP_MS / 1000.0


@dataclass(frozen=True)
class TimesyncSample:
    """One TIMESYNC answer: the offset lies in ``[low_s, high_s]`` (controller minus vehicle)."""

    received_s: float  # controller clock when the answer arrived
    rtt_s: float
    low_s: float  # ts1 - tc1
    high_s: float  # arrival - tc1

    @property
    def offset_s(self) -> float:
        """The midpoint: exact when the request and the answer took equally long."""
        return 0.5 * (self.low_s + self.high_s)


class BootTimeUnwrapper:
    """``time_boot_ms`` -> continuous vehicle seconds; ``None`` for a sample not newer than the last.

    A step back of ``reboot_backward_s`` or more is a reboot (a fresh boot clock),
    not reordering: the caller resets the vehicle's estimator. Smaller steps back
    (and repeats) are out-of-order or duplicate packets, to be dropped.
    """

    def __init__(self, reboot_backward_s: float = 2.0) -> None:
        self.reboot_backward_ms = int(reboot_backward_s * 1000)
        self._last_raw: int | None = None
        self._last_ms = 0  # unwrapped
        self.reboots = 0

    @property
    def last_s(self) -> float | None:
        """The newest accepted vehicle time (unwrapped), None before the first sample."""
        return None if self._last_raw is None else self._last_ms / 1000.0

    def unwrap(self, time_boot_ms: int) -> tuple[float, bool] | None:
        """(vehicle time in s, True if the vehicle rebooted), or None to drop the sample."""
        step = self.peek(time_boot_ms)
        if step is not None:
            self.commit(time_boot_ms, step)
        return step

    def peek(self, time_boot_ms: int) -> tuple[float, bool] | None:
        """What :meth:`unwrap` would answer, without taking the sample: the caller judges it
        first (:mod:`swarmctl.link.trust`) and commits only a sample it uses."""
        raw = int(time_boot_ms) & 0xFFFFFFFF
        if self._last_raw is None:
            return raw / 1000.0, False
        step = (raw - self._last_raw) % _WRAP_MS
        if step >= _WRAP_MS // 2:
            step -= _WRAP_MS  # backwards (a forward step of half the range is not plausible)
        if step > 0:
            return (self._last_ms + step) / 1000.0, False
        if -step < self.reboot_backward_ms:
            return None  # a duplicate (0) or overtaken by a newer sample
        return raw / 1000.0, True

    def commit(self, time_boot_ms: int, step: tuple[float, bool]) -> None:
        """Take the sample :meth:`peek` answered ``step`` for."""
        raw = int(time_boot_ms) & 0xFFFFFFFF
        if step[1]:
            self.reboots += 1
        if self._last_raw is None or step[1]:
            self._last_ms = raw
        else:
            forward = (raw - self._last_raw) % _WRAP_MS
            self._last_ms += forward
        self._last_raw = raw


class TimesyncEstimator:
    """One vehicle's clock offset, from TIMESYNC answers or, failing those, sample arrivals.

    ``window``: TIMESYNC answers kept (at 1 Hz, 16 s of them); ``arrival_window_s``:
    controller seconds of position samples the fallback takes its minimum over;
    ``tolerance_s``: slack on the answers' bounds (clock resolution, drift over
    the window) before two answers are called inconsistent.
    """

    def __init__(
        self,
        *,
        window: int = 16,
        arrival_window_s: float = 5.0,
        tolerance_s: float = 0.002,
        max_pending: int = 32,
    ) -> None:
        self.window = window
        self.arrival_window_s = arrival_window_s
        self.tolerance_s = tolerance_s
        self.max_pending = max_pending
        self._pending: OrderedDict[int, float] = OrderedDict()  # ts1 (ns) -> controller s sent
        self._last_ts1_ns = -1
        self.requests = 0  # requests sent since the last reset
        self.last_request_s: float | None = None
        self.answers = 0  # answers accepted since the last reset
        self.resets = 0
        self._samples: deque[TimesyncSample] = deque(maxlen=window)
        self._timesync_offset_s: float | None = None
        self._bounds: tuple[float, float] | None = None
        # the window's extreme round trips, kept as the window changes: the control loop
        # reads both for every vehicle at every tick
        self._best_rtt_s: float | None = None
        self._worst_rtt_s: float | None = None
        # Sliding-window minimum of (arrival - vehicle time): a deque increasing in value.
        self._arrivals: deque[tuple[float, float]] = deque()
        self._last_vehicle_s: float | None = None

    # ------------------------------------------------------------ inputs

    def request(self, now_s: float) -> int:
        """A new request's ``ts1`` (controller clock in ns), remembered to match its answer."""
        ts1 = max(round(now_s * 1e9), self._last_ts1_ns + 1, 0)
        self._last_ts1_ns = ts1
        self._pending[ts1] = now_s
        while len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
        self.requests += 1
        self.last_request_s = now_s
        return ts1

    def add_timesync(self, tc1_ns: int, ts1_ns: int, now_s: float) -> bool:
        """An answer (``tc1`` = vehicle ns, ``ts1`` = our request's, echoed) received at ``now_s``.

        False when it answers no request of ours (another ground station's, a
        duplicate, one too old to remember) or is impossible (negative round trip).
        """
        sent_s = self._pending.pop(ts1_ns, None)
        if sent_s is None or tc1_ns <= 0:
            return False
        ts1_s = ts1_ns / 1e9
        rtt_s = now_s - ts1_s
        if rtt_s < 0.0:
            return False
        tc1_s = tc1_ns / 1e9
        if self._last_vehicle_s is not None:
            # time_boot_ms wraps, tc1 does not: compare them modulo 2^32 ms.
            tc1_s -= WRAP_S * round((tc1_s - self._last_vehicle_s) / WRAP_S)
        new = TimesyncSample(now_s, rtt_s, ts1_s - tc1_s, now_s - tc1_s)
        tol = self.tolerance_s
        kept = [s for s in self._samples if s.low_s - tol <= new.high_s and new.low_s <= s.high_s + tol]
        if self._samples and not kept:
            self.resets += 1  # nothing agrees with the newest: the clock jumped
        self._samples.clear()
        self._samples.extend(kept[-(self.window - 1) :] if self.window > 1 else [])
        self._samples.append(new)
        self.answers += 1
        self._update()
        return True

    def add_arrival(self, vehicle_time_s: float, arrival_s: float) -> None:
        """A position sample stamped ``vehicle_time_s`` (unwrapped) that arrived at ``arrival_s``."""
        value = arrival_s - vehicle_time_s
        q = self._arrivals
        while q and q[-1][1] >= value:
            q.pop()
        q.append((arrival_s, value))
        horizon = arrival_s - self.arrival_window_s
        while q[0][0] < horizon:
            q.popleft()
        self._last_vehicle_s = vehicle_time_s

    def reset(self) -> None:
        """Forget every sample (the vehicle rebooted); requests still in flight stay matchable."""
        self._samples.clear()
        self._arrivals.clear()
        self._timesync_offset_s = None
        self._bounds = None
        self._best_rtt_s = self._worst_rtt_s = None
        self._last_vehicle_s = None
        self.requests = 0
        self.answers = 0
        self.resets += 1

    def _update(self) -> None:
        best = min(reversed(self._samples), key=lambda s: s.rtt_s)  # ties: the newest
        self._best_rtt_s = best.rtt_s
        self._worst_rtt_s = max(s.rtt_s for s in self._samples)
        low = max(s.low_s for s in self._samples)
        high = min(s.high_s for s in self._samples)
        offset = best.offset_s
        if low <= high:
            offset = min(max(offset, low), high)
            self._bounds = (low, high)
        else:  # consistent only within the tolerance: trust the best answer's own bounds
            self._bounds = (best.low_s, best.high_s)
        self._timesync_offset_s = offset

    # ------------------------------------------------------------ outputs

    @property
    def source(self) -> Source | None:
        """Where ``offset_s`` comes from: "timesync", "arrival" (the fallback) or None (nothing yet)."""
        if self._timesync_offset_s is not None:
            return TIMESYNC
        return ARRIVAL if self._arrivals else None

    @property
    def offset_s(self) -> float | None:
        """Controller clock minus vehicle boot clock (s), None before any sample."""
        arrival = self._arrivals[0][1] if self._arrivals else None
        ts = self._timesync_offset_s
        if ts is None:
            return arrival
        return ts if arrival is None else min(ts, arrival)

    @property
    def samples(self) -> int:
        """TIMESYNC answers in the window (0: the offset, if any, is the arrival fallback)."""
        return len(self._samples)

    @property
    def rtt_s(self) -> float | None:
        """Round trip of the newest TIMESYNC answer, None before one."""
        return self._samples[-1].rtt_s if self._samples else None

    @property
    def best_rtt_s(self) -> float | None:
        """Smallest round trip in the window: the one the estimate rests on."""
        return self._best_rtt_s

    @property
    def worst_rtt_s(self) -> float | None:
        """Largest round trip in the window: with jitter, a bound on a command's way out is half of it."""
        return self._worst_rtt_s

    @property
    def uncertainty_s(self) -> float | None:
        """Worst-case error of ``offset_s`` given the TIMESYNC bounds; None for the fallback,
        whose error (the link's unknown minimum latency) it cannot bound."""
        offset = self.offset_s
        if self._bounds is None or offset is None:
            return None
        low, high = self._bounds
        return max(offset - low, high - offset, 0.0)

    def to_controller_time(self, vehicle_time_s: float) -> float:
        """The controller-clock time of a vehicle timestamp (unwrapped s); NaN before any sample."""
        offset = self.offset_s
        return math.nan if offset is None else vehicle_time_s + offset
