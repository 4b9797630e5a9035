"""Staleness is judged by how old a position *measurement* is, not by when it arrived."""

from __future__ import annotations

import dataclasses

import pytest

from swarmctl.vehicle_fsm import EventKind
from tests.test_control import _Clock, _loop, _mission, _place


def test_samples_that_arrive_fresh_but_are_old_make_a_vehicle_stale() -> None:
    clock = _Clock()
    events: list[tuple[str, EventKind, str | None]] = []
    loop = _loop(_mission(), clock, [(0, 0, -10), (0, 3, -10), (3, 0, -10)], events=events)
    loop.tick(clock.now())
    for _ in range(5):
        clock.t += 0.1
        for fv in loop.vehicles:
            _place(fv.state, fv.last_position_ned_m, clock.now())  # every sample just arrived ...
        v3 = loop.vehicles[2].state
        gp = v3.global_position
        assert gp is not None
        # ... but v3's were measured 1.5 s ago (latency > stale_after_s = 1 s).
        v3.global_position = dataclasses.replace(gp, sample_time=gp.time - 1.5)
        loop.tick(clock.now())
    assert events == [("v3", EventKind.TELEMETRY_STALE, "hold")]
    v3 = loop.vehicles[2].state
    assert v3.position_age_s(clock.now()) == pytest.approx(1.5)  # by arrival it would be 0
