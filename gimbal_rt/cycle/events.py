"""What the cycle reports besides its rows: one :class:`Event` per thing that happened.

Owns the event record and the list of kinds (the Cycle contract in docs/design.md). An event is
made on the cycle's thread only when something happens (never per cycle) and handed to the
sinks, which must only queue it. Must not encode or publish.

``bridged`` comes in pairs per axis: ``phase`` "start" at the first stale cycle, "end" (with
``cycles``, the run's length) at the first fresh cycle after it or where the loop opened, so the
axis was stale over [end.k - cycles, end.k). ``timing`` with ``skipped``: a stall the clock
re-anchored after. ``goal_accepted`` / ``goal_refused`` carry the raw ``request``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Event", "EVENT_KINDS"]

#: Every kind the cycle emits, with the keys of its ``data``.
EVENT_KINDS: Mapping[str, tuple[str, ...]] = {
    "goal_accepted": ("id", "target", "tilt", "arrive", "t_arrive", "stretched", "queue",
                      "request"),
    "goal_refused": ("id", "error", "field", "request"),
    "goal_replaced": ("id", "by"),
    "goal_reached": ("id", "error_deg"),
    "command": ("command", "ok", "error"),
    "state": ("from", "to", "cause"),
    "drive_fault": ("node", "code", "text"),
    "quick_stop": ("cause",),
    "fault_reset": (),
    "enabled": (),
    "enable_failed": ("cause",),
    "timing": ("overruns", "lateness_us", "stall_ms", "skipped"),
    "bridged": ("axis", "phase", "cycles", "count"),
    "log_dropped": ("n",),
    # frames that cannot be the drives' (gimbal_rt.fieldbus.master), at most once per second
    # per ``what`` and node: "implausible" / "duplicate" TPDO1s (not used), "spoofed_boot",
    # "heartbeat" (contradicting the node's PDOs), "foreign_sync" (``node`` None); ``n``:
    # since the last such event, ``total``: since the start
    "bus_spoof": ("what", "node", "n", "total"),
    # raised by the service, not the cycle (k None): the MCAP log's writer ended
    # (gimbal_rt.log.sink.McapSink.health); ``cycle``: the cycle count then
    "log_failed": ("error", "file", "cycle"),
    # the inbox under load (gimbal_rt.cycle.inbox), at most once per second each: goals
    # superseded by a newer one before reaching the planner; goals refused at once
    # (``refused_full``, ticketed) or dropped (``dropped``, ticketless) by a full inbox.
    # ``n``: since the last such event, ``total``: since the start.
    "goals_coalesced": ("n", "total"),
    # an exception in a cycle (at most once per second): ``error`` its one line, ``traceback``
    # its text (the last TRACEBACK_MAX characters), ``count`` exceptions since the start; the
    # cycle goes on (a controlled stop, then the drives disabled)
    "cycle_error": ("error", "traceback", "count"),
    "goal_dropped": ("n", "dropped", "refused_full", "total"),
}


@dataclass(frozen=True)
class Event:
    """Something that happened in cycle ``k`` (``t`` = k dt); ``data`` is JSON-able."""

    k: int
    t: float
    kind: str
    data: Mapping[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The event as one JSON object (``k``, ``t``, ``kind`` and the data's keys)."""
        return {"k": self.k, "t": self.t, "kind": self.kind, **self.data}
