"""The heartbeat consumer of the master (CiA 301): when each node was last heard, and its loss.

Owns the time of each node's last heartbeat, the lost flags (a node whose heartbeat is lost
has an unknown state until it speaks again) and the limit: ``factor`` x the producer time, on
the master's own time base (the SYNC count in lockstep with a pump, CLOCK_MONOTONIC
otherwise, never the controller's clock; the coordinator's ``now``). Must not read a
heartbeat's NMT state (nmt.py's BootWatch does).
"""

from __future__ import annotations

from collections.abc import Sequence

from gimbal_rt.fieldbus.latch import CauseLatch
from gimbal_rt.hardware import Cause, CauseKind
from protocol.cia402 import State

__all__ = ["HeartbeatConsumer"]


class HeartbeatConsumer:
    def __init__(self, nodes: Sequence[int], producer_ms: int, factor: float,
                 latch: CauseLatch) -> None:
        n = len(nodes)
        self.nodes = tuple(nodes)
        self.producer_ms = producer_ms
        self.t = [0.0] * n
        self.lost = [False] * n  # heartbeat lost (until the next one): state unknown
        self.limit = factor * producer_ms * 1e-3  # s; 0: no heartbeat consumed
        self._latch = latch

    def heard(self, i: int, now: float) -> None:
        self.t[i] = now
        self.lost[i] = False

    def check(self, now: float, states: list[State | None]) -> None:
        """Per cycle (only when ``limit``): a node silent beyond the limit is lost, its state
        unknown, and the cause (O(nodes), no allocation when well)."""
        limit = self.limit
        for i, t in enumerate(self.t):
            if now - t <= limit:
                continue
            if not self.lost[i]:
                self.lost[i] = True
                states[i] = None  # unknown until it speaks again
            if self._latch.cause is None:
                self._latch.cause = Cause(
                    CauseKind.HEARTBEAT_LOST,
                    f"node {self.nodes[i]}: heartbeat lost (none for {(now - t) * 1e3:.0f} ms, "
                    f"producer time {self.producer_ms} ms)", node=self.nodes[i])
