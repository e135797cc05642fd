"""Where the cycle's helper threads do their Python work: not across the cycle's next wake-up.

Owns :class:`HelperGate`. Buys: a helper thread (the zenoh publisher, the log's event
forwarder) that holds the GIL when the cycle wakes keeps the cycle waiting for up to a switch
interval, and one preempted while holding it keeps the cycle waiting until it runs again; the
gate keeps their bursts out of the wake-up and raises them above ordinary load (figures:
docs/benchmarks.md "Why the clock's mechanisms"). Must not block a helper for long, nor touch
the cycle's own thread.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable

from gimbal_rt.cycle.clock import RealtimeClock

__all__ = ["HelperGate"]


class HelperGate:
    """Where a helper thread of the cycle's process (the zenoh publisher, the log's event
    forwarder) does its Python work: not across the cycle's next wake-up.

    A thread that holds the GIL when the cycle wakes keeps the cycle waiting for up to a switch
    interval; woken in the cycle's ``idle`` it starts in the time left before the next
    deadline, but a burst of work (the events of a goal, echoed, encoded, published and
    forwarded) can run into that deadline. :meth:`wait`, called before a batch of ``units``
    such units of work, returns at once while the cycle's next wake-up (its deadline minus the
    clock's spin) is at least ``units`` x ``need_s`` away (``units`` capped at ``max_units``),
    and otherwise sleeps, once, until ``work_s`` after that wake-up, when the cycle's bus wait
    and compute are normally done (the window left then, a period less ``work_s`` and the
    spin, is what a batch gets). It never waits while the clock does not run or the cycle is
    behind by more than ``work_s`` (a stall, a start-up), and never more than once a call: it
    cannot block a helper for long. ``next_cycle``: the index of the cycle due next
    (``Cycle.k``).

    ``priority``: the SCHED_FIFO priority a helper thread takes at its first :meth:`wait`
    (None: its policy is left alone; the service gives 1, the lowest, when the cycle runs
    SCHED_FIFO). Why: a helper that holds the GIL and is preempted by ordinary load on its CPU
    (a goal flood's zenoh receive threads, any other process) keeps the GIL, and the cycle
    waits, after its wake-up, until that helper runs again. Their work is bounded by what the
    cycle produces (its events, its state rate), so they cannot starve that CPU's ordinary
    threads.
    """

    def __init__(self, clock: RealtimeClock, next_cycle: Callable[[], int],
                 need_s: float = 200e-6, work_s: float = 600e-6, max_units: int = 3,
                 priority: int | None = None) -> None:
        if priority is not None and not 1 <= priority <= 99:
            raise ValueError(f"helper priority: expected 1..99, got {priority!r}")
        self._clock = clock
        self._next = next_cycle
        self.need_ns = round(need_s * 1e9)
        self.max_units = max_units
        self.work_ns = round(work_s * 1e9)
        self.priority = priority
        #: Native ids of the threads raised to ``priority`` (or refused: tried once each).
        self.raised: set[int] = set()
        #: Waits made so far (for the curious; not on any path that matters).
        self.waits = 0

    def wait(self, units: int = 1) -> None:
        """Before ``units`` units of work (a batch of messages): room for all of them, up to
        ``max_units`` (a larger backlog goes in one window: waiting a window per few messages
        would let a flood's events outrun the helper)."""
        c = self._clock
        if not c.started:
            return
        if self.priority is not None and (tid := threading.get_native_id()) not in self.raised:
            self._raise(tid, self.priority)
        room = c.deadline_ns(self._next()) - c.spin_ns - time.monotonic_ns()
        if room >= self.need_ns * min(max(units, 1), self.max_units):
            return
        pause = room + self.work_ns
        if pause > 0:
            self.waits += 1
            time.sleep(pause * 1e-9)

    def _raise(self, tid: int, priority: int) -> None:
        self.raised.add(tid)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            pass  # not permitted: the cycle's own priority was refused too, and warned about
