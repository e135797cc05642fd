"""The garbage-collection policy of a RealtimeClock (gimbal_rt.cycle.clock, docs/design.md "One
cycle"): automatic collection off while it runs, the young generations collected in the
cycle's slack only, and the cycle itself making no reference cycles (lockstep, busless)."""

from __future__ import annotations

import gc
import time
import weakref
from collections.abc import Iterator

import pytest

from gimbal_rt.cycle.clock import GC_FORCE, GC_YOUNG, RealtimeClock
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import load_scenario
from gimbal_rt.sim.summary import MetricsSink


class _Node:
    """A container that can be weakly referenced and made part of a cycle."""

    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycles(n: int) -> list[weakref.ref[_Node]]:
    """``n`` two-object reference cycles, unreachable once this returns; weak refs to them."""
    refs = []
    for _ in range(n):
        a, b = _Node(), _Node()
        a.other, b.other = b, a
        refs.append(weakref.ref(a))
    return refs


def _alive(refs: list[weakref.ref[_Node]]) -> int:
    return sum(r() is not None for r in refs)


@pytest.fixture
def gc_state() -> Iterator[None]:
    was = gc.isenabled()
    yield
    gc.unfreeze()
    if was:
        gc.enable()


def test_collects_cycles_in_the_slack_and_gives_gc_back(gc_state: None) -> None:
    # 10 ms period: every wait has ~9.8 ms of sleep ahead, far over GC_SLACK_NS.
    clock = RealtimeClock(1e-2, lock_memory=False, align=False, switch_interval=None,
                          warn=lambda m: None)
    gc.enable()
    clock.start()
    try:
        assert not gc.isenabled()  # no automatic collection while the clock runs
        refs: list[weakref.ref[_Node]] = []
        for k in range(20):
            refs += _cycles(GC_YOUNG // 2 + 10)  # over the young threshold every cycle
            clock.wait(k)
        clock.wait(20)
        # each cycle's garbage was found by the collection before the next sleep
        assert _alive(refs[:-(GC_YOUNG // 2 + 10)]) == 0
        assert sum(clock.gc_runs) >= 19
        assert clock.gc_found >= 19 * 2 * (GC_YOUNG // 2 + 10)
        # collections of the older generations happen too (CPython's 10:1)
        assert clock.gc_runs[1] >= 1
    finally:
        clock.stop()
    assert gc.isenabled() and gc.get_freeze_count() == 0  # given back


def test_no_collection_without_slack_until_forced(gc_state: None) -> None:
    clock = RealtimeClock(2e-3, lock_memory=False, align=False, switch_interval=None,
                          warn=lambda m: None)
    clock.start()
    try:
        refs = _cycles(GC_YOUNG)  # due, but there is no slack: the deadline is behind
        time.sleep(0.02)
        clock.wait(0)
        assert sum(clock.gc_runs) == 0 and _alive(refs) == GC_YOUNG
        # far more pending than GC_FORCE: collected even though the cycle is late
        refs += _cycles(GC_FORCE // 2 + 1)
        time.sleep(0.02)
        clock.wait(1)
        assert sum(clock.gc_runs) == 1 and _alive(refs) == 0
    finally:
        clock.stop()


def test_a_lockstep_cycle_makes_no_reference_cycles(gc_state: None) -> None:
    """FTC, feed-forward, goals queued and arriving: 3,000 cycles after a warm-up leave no
    unreachable object behind (all freed by reference counting)."""
    sc = load_scenario("scenarios/table-4-2-ftc.toml")
    runner = SimRunner(sc, record=False)
    runner.cycle.set_sinks([MetricsSink(runner.metrics, background=False, record=None)])
    runner.cycle.run(1000)
    gc.collect()
    gc.disable()
    gc.freeze()
    try:
        runner.cycle.run(3000)
        gc.set_debug(gc.DEBUG_SAVEALL)
        found = gc.collect()
        kinds = sorted({type(o).__name__ for o in gc.garbage})
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
    assert runner.cycle.k == 4000
    assert found == 0, f"{found} unreachable objects over 3000 cycles: {kinds[:10]}"
