"""A rate limit on a clock: at most one keep per period, admitting one up to 10 % early.

Snapshots taken right after control ticks (whose start times jitter) would otherwise
lose one in two at the nominal rate; the schedule advances a whole period per keep,
so over any stretch the rate stays at most ``1 / period_s``.
"""

from __future__ import annotations

__all__ = ["RateSchedule"]

_EARLY = 0.1  # of a period: how early a keep may come


class RateSchedule:
    """``if schedule.keep(now_s): ...``: True at most once per ``period_s`` of ``now_s``."""

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        self.period_s = period_s
        self.due_s: float | None = None  # when the next keep is due; None: the first is

    def is_due(self, now_s: float) -> bool:
        return self.due_s is None or now_s >= self.due_s - _EARLY * self.period_s

    def keep(self, now_s: float) -> bool:
        """True (and the schedule advances) if a keep is due at ``now_s``."""
        if not self.is_due(now_s):
            return False
        due = self.due_s
        self.due_s = (now_s + self.period_s if due is None
                      else max(due + self.period_s, now_s + (1.0 - _EARLY) * self.period_s))
        return True
