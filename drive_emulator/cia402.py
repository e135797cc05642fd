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
    TRANSITIONS,
    Command,
    QuickStop,
    State,
    decode_command,
    state_bits,
)

__all__ = ["PowerStateMachine", "POWERED"]

# States in which the power stage drives the motor.
POWERED = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})

S = State  # short name for the state table below

#: The commanded transitions of the shared table: (state, command) -> (number, target).
_COMMANDED: dict[tuple[State, Command], tuple[int, State]] = {
    (t.source, t.command): (t.number, t.target) for t in TRANSITIONS
    if t.source is not None and t.command is not None}
#: The commands a controlword's low byte matches (bits 8-15 never select a command).
_COMMANDS: tuple[tuple[Command, ...], ...] = tuple(decode_command(cw) for cw in range(256))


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
                number, self.state = _COMMANDED[(S.FAULT, Command.FAULT_RESET)]
                return number
            return 0
        if bit7 or st in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
            return 0
        # The command patterns overlap in pairs (switch on / disable operation, enable
        # operation / switch on + enable); the present state picks the one with a transition.
        for command in _COMMANDS[cw & 0xFF]:
            hit = _COMMANDED.get((st, command))
            if hit is None:
                continue
            number, target = hit
            option = QuickStop(self.quick_stop_option)
            if number == 16 and not option.stays:
                return 0  # back to OPERATION ENABLED only for options 5-8
            if number == 11 and option == QuickStop.DISABLE:
                # option 0: no ramp, the drive function is disabled at once (11 then 12)
                self.state = S.SWITCH_ON_DISABLED
                return 12
            self.state = target
            return number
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

