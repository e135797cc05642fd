"""Where each cycle's row and events go: the :class:`Sink` protocol and the simple sinks.

Owns the contract of a sink (called on the cycle's thread once per cycle after ``write``:
``on_cycle`` and ``on_event`` must only hand the data over, O(1), no I/O, no encoding) and the
sinks every user of the cycle needs: :class:`RecordSink` (the full in-memory record, for tests,
plots, the demo), :class:`CallbackSink` (a function per row) and :class:`EventList` (the events,
in memory). The summary metrics (gimbal_rt.sim.summary.MetricsSink), the state publisher and
the MCAP logger are sinks too, in their own packages. Must not run the cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.record import CycleRecord

__all__ = ["Sink", "RecordSink", "CallbackSink", "EventList"]

Row = tuple[float, ...]


class Sink(Protocol):
    """A sink may set ``rows = False`` (class attribute) to be spared ``on_cycle`` calls.

    Optional: ``idle()``, called once per cycle after the cycle's work is done (its row out,
    before it waits for the next deadline). A sink that hands over to a thread of its own wakes
    that thread there, not in ``on_event``: a thread woken in the middle of the cycle competes
    with it for the GIL (and, the switch interval being 0.2 ms, takes it for that long), one
    woken in ``idle`` has the time left until the next deadline. ``idle`` must be O(1) when
    nothing is pending.
    """

    def on_cycle(self, row: Row) -> None:
        """This cycle's row (record.COLUMNS order); hand it over, nothing else."""

    def on_event(self, event: Event) -> None:
        """Something happened (see gimbal_rt.cycle.events); hand it over, nothing else."""

    def close(self) -> None:
        """The run is over: flush what was handed over (off the cycle's clock)."""


class RecordSink:
    """Every row into a :class:`CycleRecord` (preallocate it to the run's length: appending
    past its rows grows the array, which a timed run must not do)."""

    def __init__(self, record: CycleRecord | None = None, cycles: int = 0) -> None:
        self.record = record if record is not None else CycleRecord(cycles)
        self.on_cycle: Callable[[Row], None] = self.record.append
        self.events: list[Event] = []

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    def close(self) -> None:
        pass


class CallbackSink:
    """``fn(row)`` every cycle (the old ``SimRunner(hook=...)``); ``fn`` must be O(1)."""

    def __init__(self, fn: Callable[[Row], None],
                 on_event: Callable[[Event], None] | None = None) -> None:
        self.on_cycle = fn
        self._ev = on_event

    def on_event(self, event: Event) -> None:
        if self._ev is not None:
            self._ev(event)

    def close(self) -> None:
        pass


class EventList:
    """The events only, kept in a list (tests, the sim summary)."""

    rows = False

    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_cycle(self, row: Row) -> None:
        pass

    def on_event(self, event: Event) -> None:
        self.events.append(event)

    def close(self) -> None:
        pass

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]
