"""swarmctl fly's snapshot feed: full snapshots at their rate, motion frames between, each
right after a control tick. On a virtual clock (a stand-in for the flight's clock and loop
that only keeps time: the feed's schedule is the subject, not a flight)."""

from __future__ import annotations

import asyncio
import math
from typing import Any, cast

import pytest

from swarmctl.flight import Flight
from swarmctl.flight.feed import snapshot_feed
from swarmctl.rate import RateSchedule


class _VirtualFlight:
    """The three things the feed uses: ``clock`` (now, sleep), ``loop`` (period_s,
    after_next_tick: to the end of the next 20 Hz tick, 3 ms after its start) and
    ``snapshot()``."""

    def __init__(self) -> None:
        self.t = 0.0
        self.clock, self.loop = self, self
        self.period_s = 0.05
        self.ticks_ended: list[float] = []

    def now(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += seconds
        await asyncio.sleep(0)

    async def after_next_tick(self, timeout_s: float = 0.5) -> None:
        start = math.floor(self.t / self.period_s + 1e-9) * self.period_s + self.period_s
        self.t = start + 0.003
        self.ticks_ended.append(self.t)
        await asyncio.sleep(0)

    def snapshot(self) -> float:
        return self.t


async def _frames(snapshot_hz: float, frame_hz: float | None, seconds: float) -> list[Any]:
    flight = _VirtualFlight()
    frames: list[Any] = []

    def on_frame(snapshot: Any) -> None:
        frames.append((flight.t, snapshot))
        if flight.t >= seconds:
            raise asyncio.CancelledError

    with pytest.raises(asyncio.CancelledError):
        await snapshot_feed(cast(Flight, flight), on_frame, snapshot_hz=snapshot_hz, frame_hz=frame_hz)
    assert all(t in flight.ticks_ended for t, _ in frames)  # every frame right after a tick
    return frames


async def test_the_console_gets_10_hz_frames_of_which_4_hz_are_snapshots() -> None:
    frames = await _frames(4.0, 10.0, 10.0)
    full = [t for t, s in frames if s is not None]
    assert 99 <= len(frames) <= 101  # 10 Hz (every other 20 Hz tick)
    assert 39 <= len(full) <= 41  # 4 Hz of them full
    assert all(s == t for t, s in frames if s is not None)  # the snapshot of that moment


async def test_without_a_console_every_frame_is_a_snapshot_at_its_rate() -> None:
    frames = await _frames(4.0, None, 10.0)
    assert all(s is not None for _, s in frames)
    assert 39 <= len(frames) <= 41


def test_the_rate_schedule_keeps_one_per_period_admitting_ten_percent_early() -> None:
    s = RateSchedule(0.1)
    assert s.keep(0.0) and not s.keep(0.05) and s.keep(0.091) and not s.keep(0.15)
    assert s.keep(0.2)  # the schedule advanced a period per keep: 0.1, then 0.2
    with pytest.raises(ValueError):
        RateSchedule(0.0)
