"""The flight's snapshot feed: what ``swarmctl fly`` hands its telemetry and console.

Right after a control tick (``ControlLoop.after_next_tick``: the work then comes out of
the slack before the next tick, not out of its start time), at ``frame_hz``: each
frame is ``on_frame(snapshot)`` with a full :class:`~swarmctl.state.SwarmSnapshot` when
one is due (``snapshot_hz``), else ``on_frame(None)`` (the console then sends only the
vehicles' motion, from the tick's arrays). A full snapshot of 250 vehicles costs a few
milliseconds of the event loop; taking one only at ``snapshot_hz`` keeps that cost the
same with or without a 10 Hz console.
"""

from __future__ import annotations

from collections.abc import Callable

from swarmctl.flight.supervisor import Flight
from swarmctl.rate import RateSchedule
from swarmctl.state import SwarmSnapshot

__all__ = ["snapshot_feed"]


async def snapshot_feed(
    flight: Flight,
    on_frame: Callable[[SwarmSnapshot | None], None],
    *,
    snapshot_hz: float,
    frame_hz: float | None = None,
    tick_wait_s: float = 0.5,
) -> None:
    """Run until cancelled; ``frame_hz`` None or below ``snapshot_hz``: every frame is full."""
    frame_hz = max(snapshot_hz, frame_hz or 0.0)
    full = RateSchedule(1.0 / snapshot_hz)
    # sleep to half a control tick before the next frame is due, then take it after that
    # tick: one frame per period (sleeping the whole period, then waiting for a tick, gave
    # 10 Hz only every third 20 Hz tick)
    pause_s = max(0.0, 1.0 / frame_hz - 0.5 * flight.loop.period_s)
    clock = flight.clock
    while True:
        await flight.loop.after_next_tick(tick_wait_s)
        on_frame(flight.snapshot() if full.keep(clock.now()) else None)
        await clock.sleep(pause_s)
