"""The CiA 402 power state machine of one drive, driven by controlwords and drive events.

Owns the state and the rules for moving between states (every numbered transition of
``protocol.cia402.TRANSITIONS``, the fault reset on the rising edge of controlword bit 7, the
quick stop option's effect on transitions 11, 12 and 16). Pure: no bus, no clock, no torque;
the drive (``drive.py``) asks it what to do and tells it when a ramp or a fault reaction has
finished. Every method returns the number of the transition taken (0: none), so callers and
tests can check the path.
"""

from __future__ import annotations

from protocol.cia402 import (
    CW_FAULT_RESET,
    QuickStop,
    State,
    state_bits,
)

__all__ = ["PowerStateMachine", "POWERED"]

# States in which the power stage drives the motor.
POWERED = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})

S = State  # short name for the state table below


class PowerStateMachine:
    """State + the last controlword's bit 7 (for the rising edge)."""

    __slots__ = ("state", "_last_bit7", "powered_at_fault", "quick_stop_option")

    def __init__(self) -> None:
        self.state = S.NOT_READY_TO_SWITCH_ON
        self._last_bit7 = False
        self.powered_at_fault = False  # was the power stage on when the fault came
        self.quick_stop_option = QuickStop.QUICK_STOP_RAMP

    def boot(self) -> int:
        """Transitions 0 and 1: power-up, self-test passed, SWITCH ON DISABLED."""
        self.state = S.SWITCH_ON_DISABLED
        self._last_bit7 = False
        self.powered_at_fault = False
        return 1

    @property
    def powered(self) -> bool:
        return self.state in POWERED

    def controlword(self, cw: int, fault_cleared: bool = True) -> int:
        """Apply controlword ``cw``; ``fault_cleared``: the cause of a fault is gone.

        Decoding follows the command patterns of CiA 402 (bit 7 clear for every command but
        fault reset); the fault reset acts only on a 0 -> 1 edge of bit 7, in FAULT.
        """
        bit7 = bool(cw & CW_FAULT_RESET)
        edge = bit7 and not self._last_bit7
        self._last_bit7 = bit7
        st = self.state
        if st is S.FAULT:
            if edge and fault_cleared:
                self.state = S.SWITCH_ON_DISABLED
                return 15
            return 0
        if bit7 or st in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
            return 0
        low = cw & 0x0F
        if not cw & 0x02:  # disable voltage: 0xxx xx0x
            if st is S.READY_TO_SWITCH_ON:
                self.state = S.SWITCH_ON_DISABLED
                return 7
            if st is S.OPERATION_ENABLED:
                self.state = S.SWITCH_ON_DISABLED
                return 9
            if st is S.SWITCHED_ON:
                self.state = S.SWITCH_ON_DISABLED
                return 10
            if st is S.QUICK_STOP_ACTIVE:
                self.state = S.SWITCH_ON_DISABLED
                return 12
            return 0
        if not cw & 0x04:  # quick stop: 0xxx x01x
            if st is S.READY_TO_SWITCH_ON:
                self.state = S.SWITCH_ON_DISABLED
                return 7
            if st is S.SWITCHED_ON:
                self.state = S.SWITCH_ON_DISABLED
                return 10
            if st is S.OPERATION_ENABLED:
                if self.quick_stop_option == QuickStop.DISABLE:
                    # option 0: no ramp, the drive function is disabled at once (11 then 12)
                    self.state = S.SWITCH_ON_DISABLED
                    return 12
                self.state = S.QUICK_STOP_ACTIVE
                return 11
            return 0
        if not cw & 0x01:  # shutdown: 0xxx x110
            if st is S.SWITCH_ON_DISABLED:
                self.state = S.READY_TO_SWITCH_ON
                return 2
            if st is S.SWITCHED_ON:
                self.state = S.READY_TO_SWITCH_ON
                return 6
            if st is S.OPERATION_ENABLED:
                self.state = S.READY_TO_SWITCH_ON
                return 8
            return 0
        if low == 0x07:  # switch on / disable operation: 0xxx 0111
            if st is S.READY_TO_SWITCH_ON:
                self.state = S.SWITCHED_ON
                return 3
            if st is S.OPERATION_ENABLED:
                self.state = S.SWITCHED_ON
                return 5
            return 0
        # low == 0x0F: enable operation (or switch on + enable from READY TO SWITCH ON)
        if st is S.SWITCHED_ON:
            self.state = S.OPERATION_ENABLED
            return 4
        if st is S.READY_TO_SWITCH_ON:
            self.state = S.OPERATION_ENABLED  # "switch on + enable operation": 3 then 4
            return 4
        if st is S.QUICK_STOP_ACTIVE and QuickStop(self.quick_stop_option).stays:
            self.state = S.OPERATION_ENABLED
            return 16
        return 0

    def fault(self) -> int:
        """Transition 13 (from any state but FAULT REACTION ACTIVE / FAULT): a fault occurred."""
        if self.state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
            return 0
        self.powered_at_fault = self.state in POWERED
        self.state = S.FAULT_REACTION_ACTIVE
        return 13

    def fault_reaction_done(self) -> int:
        """Transition 14: the fault reaction has finished, the power stage is off."""
        if self.state is not S.FAULT_REACTION_ACTIVE:
            return 0
        self.state = S.FAULT
        return 14

    def quick_stop_done(self) -> int:
        """End of the quick stop ramp: transition 12 for options 1-4, stay for 5-8."""
        if self.state is not S.QUICK_STOP_ACTIVE or QuickStop(self.quick_stop_option).stays:
            return 0
        self.state = S.SWITCH_ON_DISABLED
        return 12

    def statusword_bits(self) -> int:
        """State bits plus voltage-enabled (bit 4) and quick stop (bit 5, active low)."""
        st = self.state
        bits = state_bits(st)
        if st in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            bits |= 0x0010
        elif st is S.FAULT_REACTION_ACTIVE and self.powered_at_fault:
            bits |= 0x0010
        return bits

