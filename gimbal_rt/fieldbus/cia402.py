"""The CiA-402 side of the master: the statuswords, the walk to OPERATION ENABLED, quick stop.

Owns the master's phase (what the controlwords of the next RPDOs do: off, enabling, enabled,
stopping, disabled), the controlword per node, the last statusword and its state per node,
the walk's deadline and the first walk's grace. :meth:`DriveWalk.advance` sets the
controlwords from the phase and the latest statuswords (fault reset on a rising edge of bit
7, the path of CiA 402's state machine); the walk ends when every drive is OPERATION ENABLED
and its TPDO1 of the cycle was used (the TPDO2 statusword alone does not say that the cycle
has the drive's position: a lagging drive process answers its SYNCs late); a stop is a quick
stop (0x605A: the ramp, then SWITCH ON DISABLED) until every power stage is off. Latches a
drive that left OPERATION ENABLED and a walk that did not end there. Must not send (the
coordinator packs the RPDOs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from gimbal_rt.fieldbus.latch import CauseLatch
from gimbal_rt.hardware import Cause, CauseKind
from protocol.cia402 import Command, State, command_word, decode_state, path_to

__all__ = ["CW_DISABLE", "CW_QUICK_STOP", "DISABLED", "ENABLED", "ENABLING", "OFF", "STOPPING",
           "DriveWalk", "label"]

# Phases of the master (what the controlwords of the next RPDOs do).
OFF, ENABLING, ENABLED, STOPPING, DISABLED = range(5)
CW_QUICK_STOP = command_word(Command.QUICK_STOP)
CW_DISABLE = command_word(Command.DISABLE_VOLTAGE)


def label(state: State | None) -> str:
    return state.label if state is not None else "UNKNOWN"


class DriveWalk:
    """The phase and controlwords of ``nodes`` (index i = position in ``nodes``)."""

    def __init__(self, nodes: Sequence[int], latch: CauseLatch, cycle: float,
                 enable_timeout: float, enable_grace: float, current: Sequence[bool]) -> None:
        n = len(nodes)
        self.nodes = tuple(nodes)
        self.phase = OFF
        self.cw = [0] * n  # controlword each RPDO carries
        self.statusword = [0] * n
        self.state: list[State | None] = [None] * n
        self.walk_end = 0  # SYNC count by which the walk must have ended
        self.grace_end = -1  # cycle until which the first walk tolerates late TPDO1s
        self._latch = latch
        self._cycle = cycle
        self._enable_timeout = enable_timeout
        self._enable_grace = enable_grace
        self._current = current  # per node: its TPDO1 of this cycle used (the tracker's list)

    def on_statusword(self, i: int, sw: int) -> None:
        if sw != self.statusword[i] or self.state[i] is None:
            self.statusword[i] = sw
            self.on_state(i, decode_state(sw))

    def on_state(self, i: int, st: State | None) -> None:
        self.state[i] = st
        if (self.phase == ENABLED and st is not State.OPERATION_ENABLED
                and self._latch.cause is None):
            text = st.label if st is not None else "an unknown state"
            self._latch.cause = Cause(
                CauseKind.LEFT_ENABLED,
                f"node {self.nodes[i]}: drive left OPERATION ENABLED ({text}, "
                f"statusword 0x{self.statusword[i]:04X})", node=self.nodes[i])

    def disable_all(self) -> None:
        """Disable voltage on every node from the next RPDOs on."""
        for i in range(len(self.cw)):
            self.cw[i] = CW_DISABLE

    def begin(self, k: int) -> None:
        """The walk to OPERATION ENABLED from SYNC ``k`` on."""
        if self.grace_end < 0:  # the first walk after start-up
            self.grace_end = k + math.ceil(self._enable_grace / self._cycle - 1e-9)
        self.phase = ENABLING
        self.walk_end = k + max(1, math.ceil(self._enable_timeout / self._cycle - 1e-9))
        self.advance(k)

    def quick_stop(self, k: int) -> None:
        if self.phase == OFF:
            return
        self.phase = STOPPING
        self.advance(k)

    def advance(self, k: int) -> None:
        """The controlwords of the next RPDOs, from the phase and the latest statuswords."""
        phase = self.phase
        if phase == ENABLED or phase == OFF:
            return
        cw = self.cw
        states = self.state
        if phase == ENABLING and self._latch.cause is not None:
            phase = self.phase = STOPPING  # a drive lost or restarted during the walk
        if phase == ENABLING:
            done = True
            current = self._current
            for i, st in enumerate(states):
                if st is State.OPERATION_ENABLED:
                    done = done and current[i]
                    continue
                done = False
                cmd = path_to(st, State.OPERATION_ENABLED) if st is not None else None
                if cmd is Command.FAULT_RESET:
                    # the drive acts on the rising edge of bit 7: low first, then high
                    cw[i] = 0x0000 if cw[i] & 0x80 else 0x0080
                elif cmd is not None:
                    cw[i] = command_word(cmd)
            if done:
                self.phase = ENABLED
            elif k >= self.walk_end:
                bad = [i for i, st in enumerate(states) if st is not State.OPERATION_ENABLED]
                if self._latch.cause is None and bad:
                    i = bad[0]
                    others = "".join(f"; node {self.nodes[j]} {label(states[j])}"
                                     for j in bad[1:])
                    self._latch.cause = Cause(
                        CauseKind.ENABLE_FAILED,
                        f"node {self.nodes[i]}, enable, 0x6041:00 Statusword: "
                        f"{label(states[i])} (0x{self.statusword[i]:04X}), not "
                        f"OPERATION ENABLED after {self._enable_timeout:g} s{others}",
                        node=self.nodes[i])
                elif self._latch.cause is None:  # enabled, but the cycle has no position
                    i = next(j for j, ok in enumerate(current) if not ok)
                    self._latch.cause = Cause(
                        CauseKind.ENABLE_FAILED,
                        f"node {self.nodes[i]}, enable: OPERATION ENABLED, but its TPDO1 of "
                        f"the cycle (0x6064:00 Position actual) not received after "
                        f"{self._enable_timeout:g} s", node=self.nodes[i])
                self.phase = STOPPING
            return
        if phase == STOPPING:
            all_off = True
            for i, st in enumerate(states):
                if st is State.OPERATION_ENABLED or st is State.QUICK_STOP_ACTIVE:
                    cw[i] = CW_QUICK_STOP
                    all_off = False
                else:
                    cw[i] = CW_DISABLE
                    if st is State.SWITCHED_ON or st is State.FAULT_REACTION_ACTIVE:
                        all_off = False
            if all_off:
                self.phase = DISABLED
