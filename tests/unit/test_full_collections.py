"""Full garbage collections on a service's own schedule (shared/full_collections.py): the
collector's own full collections off, the young ones as they were, one full collection per
period from the loop."""

from __future__ import annotations

import gc

import pytest

from cofuse.shared.full_collections import NEVER, FullCollections


@pytest.fixture
def restored():
    before = gc.get_threshold()
    yield before
    gc.set_threshold(*before)
    gc.unfreeze()


def full_collections() -> int:
    return gc.get_stats()[2]["collections"]


def test_the_loop_runs_the_full_collections_and_the_young_ones_stay(restored):
    now = [100.0]
    collections = FullCollections(period_s=60.0, clock=lambda: now[0])
    young, middle, full = gc.get_threshold()
    assert (young, middle) == restored[:2] and full == NEVER
    assert gc.get_freeze_count() > 0  # what existed is out of later collections' sight
    done = full_collections()
    collections.tick(159.0)
    assert full_collections() == done  # not due yet
    collections.tick(160.0)
    assert full_collections() == done + 1
    collections.tick(200.0)
    assert full_collections() == done + 1  # the next one is due at 220
    collections.tick(220.0)
    assert full_collections() == done + 2


def test_a_cycle_that_outlives_the_young_collections_is_freed_by_the_loops_collection(restored):
    class Node:
        pass

    collections = FullCollections(period_s=1.0, clock=lambda: 0.0)
    a, b = Node(), Node()
    a.other, b.other = b, a
    gc.collect(1)  # the young and the middle generation: the cycle is alive, so it moves on
    gc.collect(1)
    gone = []
    import weakref
    weakref.finalize(a, gone.append, "a")
    del a, b
    gc.collect(1)
    assert gone == []  # in the old generation now: only a full collection finds it
    collections.tick(1.0)
    assert gone == ["a"]
