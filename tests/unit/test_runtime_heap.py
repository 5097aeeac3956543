"""services.runtime.heap: settle_heap freezes what is alive and leaves the collector working."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from services.runtime.heap import settle_heap


@pytest.fixture
def unfrozen() -> Iterator[None]:
    """Give the test process its heap back afterwards."""
    yield
    gc.unfreeze()


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycle() -> weakref.ref:
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def test_what_lives_at_the_call_is_frozen_and_no_longer_walked(unfrozen) -> None:
    kept = [_Node() for _ in range(100)]
    frozen = settle_heap("test")
    assert frozen == gc.get_freeze_count() >= 100
    tracked = {id(o) for o in gc.get_objects()}
    assert not any(id(node) in tracked for node in kept)  # the collector's generations skip them


def test_cyclic_garbage_made_afterwards_is_still_collected(unfrozen) -> None:
    settle_heap("test")
    ref = _cycle()
    assert ref() is not None  # only the cycle keeps it alive
    gc.collect()
    assert ref() is None


def test_garbage_alive_only_through_a_cycle_at_the_call_is_collected_first(unfrozen) -> None:
    ref = _cycle()
    settle_heap("test")  # collects before freezing: the cycle is not frozen forever
    assert ref() is None


def test_eval_builds_each_suites_town_before_settling(unfrozen) -> None:
    from clients.harness.eval import _settle_heap
    from clients.sim.towns import get_town

    _settle_heap([("busy_town", 0, 1), ("busy_town", 1, 1)], render=False)
    hits = get_town.cache_info().hits
    get_town("busy_town")
    assert get_town.cache_info().hits == hits + 1  # built once, cached
    assert gc.get_freeze_count() > 0
