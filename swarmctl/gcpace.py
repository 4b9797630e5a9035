"""Garbage collection between control ticks, not at their deadlines.

CPython's cyclic collector runs when allocations pass a threshold, wherever that
happens: in a decode, a snapshot, an MQTT publish. A collection of the older
generations at 250 vehicles takes 2-20 ms, and one running as a tick falls due makes
that tick as late. While the control loop runs, :class:`GcPacer` turns automatic
collection off and the loop calls :meth:`GcPacer.collect` right after each tick: the
collection the thresholds call for then (the oldest generation over its threshold,
as CPython chooses), in the slack before the next tick. Garbage cycles wait at most
one tick; the thresholds, and an application's own ``gc.disable()``, are honoured.

CPython (Modules/gcmodule.c, ``gc_collect_generations``) collects the oldest
generation whose count is over its threshold, and skips a full (generation 2)
collection while the objects awaiting their first one are under a quarter of the
long-lived ones; Python cannot read those two counts, so a full collection here is
also at most one per ``full_every_s`` (10 s).
"""

from __future__ import annotations

import gc
import time

__all__ = ["GcPacer"]


class GcPacer:
    """``pacer.start()``, ``pacer.collect()`` after every tick, ``pacer.stop()``."""

    def __init__(self, *, full_every_s: float = 10.0) -> None:
        self.full_every_s = full_every_s
        self.collections = [0, 0, 0]  # per generation, made by collect()
        self._paced = False
        self._last_full = time.monotonic()

    @property
    def paced(self) -> bool:
        return self._paced

    def start(self) -> None:
        """Turn automatic collection off, if it is on (else leave collection alone)."""
        if not self._paced and gc.isenabled() and gc.get_threshold()[0] > 0:
            gc.disable()
            self._paced = True
            self._last_full = time.monotonic()

    def stop(self) -> None:
        """Automatic collection back on, as :meth:`start` found it."""
        if self._paced:
            self._paced = False
            gc.enable()

    def collect(self) -> int | None:
        """The collection due now (its generation), or None: nothing due, or not pacing."""
        if not self._paced:
            return None
        count = gc.get_count()
        threshold = gc.get_threshold()
        if count[0] <= threshold[0]:
            return None
        now = time.monotonic()
        generation = 0
        if count[2] > threshold[2] and now - self._last_full >= self.full_every_s:
            generation = 2
            self._last_full = now
        elif count[1] > threshold[1]:
            generation = 1
        gc.collect(generation)
        self.collections[generation] += 1
        return generation
