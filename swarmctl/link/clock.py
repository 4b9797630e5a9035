"""Injectable clocks for the controller: wall time, or wall time scaled by a speed-up factor.

The controller never calls ``time`` or ``asyncio.sleep`` directly; it asks a clock,
so a test can fly against a SITL running N times faster than real time and every
deadline, timeout and staleness threshold scales with it.
"""

from __future__ import annotations

import asyncio
import time
from typing import Protocol

__all__ = ["Clock", "ScaledClock", "WallClock"]


class Clock(Protocol):
    """Seconds of controller time; ``wall_s`` converts a controller duration to wall seconds."""

    def now(self) -> float: ...

    def wall_s(self, seconds: float) -> float: ...

    async def sleep(self, seconds: float) -> None: ...

    async def sleep_until(self, deadline: float) -> None: ...


class ScaledClock:
    """Monotonic wall time multiplied by ``speed`` (1.0 = real time)."""

    def __init__(self, speed: float = 1.0) -> None:
        if not speed > 0.0:
            raise ValueError(f"clock speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._origin = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._origin) * self.speed

    def wall_s(self, seconds: float) -> float:
        return seconds / self.speed

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speed)

    async def sleep_until(self, deadline: float) -> None:
        await asyncio.sleep(max(0.0, deadline - self.now()) / self.speed)


class WallClock(ScaledClock):
    """Real time."""

    def __init__(self) -> None:
        super().__init__(1.0)
