"""GcPacer (swarmctl/gcpace.py): the collections the thresholds call for, made when asked."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from swarmctl.gcpace import GcPacer


@pytest.fixture
def thresholds() -> Iterator[None]:
    """Small thresholds for the test; automatic collection and thresholds restored after."""
    saved, enabled = gc.get_threshold(), gc.isenabled()
    gc.collect()
    gc.enable()
    gc.set_threshold(50, 3, 2)
    try:
        yield
    finally:
        gc.set_threshold(*saved)
        (gc.enable if enabled else gc.disable)()


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycle() -> weakref.ref[_Node]:
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def _allocate(n: int) -> list[list[int]]:
    return [[k] for k in range(n)]  # tracked containers, kept alive


def test_start_turns_automatic_collection_off_and_stop_back_on(thresholds: None) -> None:
    pacer = GcPacer()
    pacer.start()
    assert pacer.paced and not gc.isenabled()
    pacer.stop()
    assert not pacer.paced and gc.isenabled()


def test_an_application_that_turned_collection_off_keeps_it_off(thresholds: None) -> None:
    gc.disable()
    pacer = GcPacer()
    pacer.start()
    assert not pacer.paced and pacer.collect() is None
    pacer.stop()
    assert not gc.isenabled()


def test_a_garbage_cycle_waits_for_collect_and_no_longer(thresholds: None) -> None:
    pacer = GcPacer()
    pacer.start()
    try:
        ref = _cycle()
        keep = _allocate(200)  # past the generation-0 threshold: automatic collection would run
        assert ref() is not None  # it did not
        assert pacer.collect() == 0
        assert ref() is None and pacer.collections == [1, 0, 0]
        assert pacer.collect() is None  # nothing due right after
        del keep
    finally:
        pacer.stop()


def test_older_generations_follow_their_thresholds_and_full_ones_their_spacing(thresholds: None) -> None:
    pacer = GcPacer(full_every_s=0.0)
    pacer.start()
    gc.collect()  # every generation's count from 0
    try:
        made = []
        keep = []
        for _ in range(20):
            keep.append(_allocate(60))
            made.append(pacer.collect())
        # (50, 3, 2): a generation-1 collection after more than 3 of generation 0, a full one
        # after more than 2 of generation 1, as CPython's gc_collect_generations orders them
        assert made[:5] == [0, 0, 0, 0, 1] and 2 in made
        assert pacer.collections[2] >= 1 and sum(pacer.collections) == 20
        spaced = GcPacer(full_every_s=3600.0)  # no full collection within the hour
        pacer.stop()
        spaced.start()
        for _ in range(20):
            keep.append(_allocate(60))
            spaced.collect()
        assert spaced.collections[2] == 0 and spaced.collections[1] > 0
        spaced.stop()
    finally:
        pacer.stop()
