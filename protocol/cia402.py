"""CiA 402 drive profile as data: power states, controlword commands, the transition table.

Owns the bit patterns both ends of the bus agree on (IEC 61800-7-201 / CiA 402 part 2):
statusword states with their own masks (the 0x4F mask for states whose bit 5 is free, 0x6F for
the others: one mask for all states misreads SWITCH ON DISABLED with bit 5 set), controlword
commands with their masks, the numbered transitions, the quick stop option codes, the modes
of operation and the other statusword bits. Must not hold behaviour: the drive's state machine
lives in ``drive_emulator/cia402.py``, the master's use of it in ``gimbal_rt/fieldbus``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

__all__ = [
    "State", "STATE_PATTERNS", "decode_state", "state_bits",
    "Command", "COMMAND_PATTERNS", "decode_command", "command_word",
    "Transition", "TRANSITIONS", "transition_for", "path_to",
    "CW_FAULT_RESET", "CW_HALT", "SW", "QuickStop", "Mode", "SUPPORTED_MODE_BITS",
]


class State(IntEnum):
    """Power states of the drive (the values are only labels)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7

    @property
    def label(self) -> str:
        return self.name.replace("_", " ")


# State -> (statusword mask, value): bits 0-3 (ready, switched on, enabled, fault), 5 (quick
# stop, active low) and 6 (switch on disabled).
STATE_PATTERNS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x004F, 0x0000),
    State.SWITCH_ON_DISABLED: (0x004F, 0x0040),
    State.READY_TO_SWITCH_ON: (0x006F, 0x0021),
    State.SWITCHED_ON: (0x006F, 0x0023),
    State.OPERATION_ENABLED: (0x006F, 0x0027),
    State.QUICK_STOP_ACTIVE: (0x006F, 0x0007),
    State.FAULT_REACTION_ACTIVE: (0x004F, 0x000F),
    State.FAULT: (0x004F, 0x0008),
}


def decode_state(statusword: int) -> State | None:
    """The power state a statusword shows, None if its bits match no state."""
    for state, (mask, value) in STATE_PATTERNS.items():
        if statusword & mask == value:
            return state
    return None


def state_bits(state: State) -> int:
    """The canonical state bits of ``state`` (the pattern's value, free bits zero)."""
    return STATE_PATTERNS[state][1]


class SW:
    """Statusword bits other than the state bits."""

    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # active low: 0 while a quick stop is active
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT = 1 << 11
    # Bits 12 and 13 are mode specific; for the cyclic synchronous modes:
    FOLLOWS_TARGET = 1 << 12  # CSP/CST: the drive follows the cyclic target
    FOLLOWING_ERROR = 1 << 13  # CSP: following error


class Command(IntEnum):
    """Controlword device-control commands."""

    SHUTDOWN = 0
    SWITCH_ON = 1
    SWITCH_ON_ENABLE = 2  # switch on + enable operation in one word (transitions 3 + 4)
    DISABLE_VOLTAGE = 3
    QUICK_STOP = 4
    DISABLE_OPERATION = 5
    ENABLE_OPERATION = 6
    FAULT_RESET = 7


CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

# Command -> (controlword mask, value, canonical word). "Switch on" and "disable operation"
# share one pattern (0xxx 0111), and "switch on + enable" and "enable operation" another
# (0xxx 1111): which one applies depends on the present state. All patterns need bit 7 = 0:
# a word with bit 7 set is a fault reset request (acted on at its rising edge only).
COMMAND_PATTERNS: dict[Command, tuple[int, int, int]] = {
    Command.SHUTDOWN: (0x0087, 0x0006, 0x0006),
    Command.SWITCH_ON: (0x008F, 0x0007, 0x0007),
    Command.SWITCH_ON_ENABLE: (0x008F, 0x000F, 0x000F),
    Command.DISABLE_VOLTAGE: (0x0082, 0x0000, 0x0000),
    Command.QUICK_STOP: (0x0086, 0x0002, 0x0002),
    Command.DISABLE_OPERATION: (0x008F, 0x0007, 0x0007),
    Command.ENABLE_OPERATION: (0x008F, 0x000F, 0x000F),
    Command.FAULT_RESET: (0x0080, 0x0080, 0x0080),
}


def decode_command(controlword: int) -> tuple[Command, ...]:
    """Every command whose pattern ``controlword`` matches (the state picks among them)."""
    return tuple(c for c, (mask, value, _w) in COMMAND_PATTERNS.items()
                 if controlword & mask == value)


def command_word(command: Command) -> int:
    """The canonical controlword of ``command`` (for fault reset: the word after the edge)."""
    return COMMAND_PATTERNS[command][2]


@dataclass(frozen=True)
class Transition:
    """One numbered transition of the power state machine (CiA 402 figure "state machine")."""

    number: int
    source: State | None  # None: any state (transition 13)
    target: State
    command: Command | None  # None: internal event (automatic, fault, end of a ramp)


S, C = State, Command
TRANSITIONS: tuple[Transition, ...] = (
    Transition(1, S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, None),
    Transition(2, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.SWITCH_ON),
    Transition(4, S.SWITCHED_ON, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
    Transition(5, S.OPERATION_ENABLED, S.SWITCHED_ON, C.DISABLE_OPERATION),
    Transition(6, S.SWITCHED_ON, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(8, S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(9, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(11, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, C.QUICK_STOP),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, None),  # ramp done, option 1-4
    Transition(13, None, S.FAULT_REACTION_ACTIVE, None),
    Transition(14, S.FAULT_REACTION_ACTIVE, S.FAULT, None),
    Transition(15, S.FAULT, S.SWITCH_ON_DISABLED, C.FAULT_RESET),
    Transition(16, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, C.ENABLE_OPERATION),  # option 5-8
    # "Switch on + enable operation" in one word: transitions 3 and 4 together.
    Transition(4, S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED, C.SWITCH_ON_ENABLE),
)
del S, C


def transition_for(state: State, command: Command) -> Transition | None:
    """The commanded transition out of ``state`` for ``command``, None if it has none."""
    for t in TRANSITIONS:
        if t.source is state and t.command is command:
            return t
    return None


# Shortest command sequence from each state toward OPERATION ENABLED (what a master sends).
_TOWARD_ENABLED: dict[State, Command | None] = {
    State.NOT_READY_TO_SWITCH_ON: None,  # wait: transition 1 is automatic
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    State.OPERATION_ENABLED: None,
    State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    State.FAULT_REACTION_ACTIVE: None,  # wait: transition 14 is automatic
    State.FAULT: Command.FAULT_RESET,
}


def path_to(state: State, target: State) -> Command | None:
    """The next command to send from ``state`` toward ``target`` (None: nothing to send now).

    Supports the targets a master asks for: OPERATION ENABLED, SWITCHED ON, READY TO SWITCH ON
    and SWITCH ON DISABLED.
    """
    if state is target:
        return None
    if target is State.OPERATION_ENABLED:
        return _TOWARD_ENABLED[state]
    if target is State.SWITCH_ON_DISABLED:
        if state is State.FAULT:
            return Command.FAULT_RESET
        if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
            return None
        return Command.DISABLE_VOLTAGE
    if target is State.READY_TO_SWITCH_ON:
        if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
            return None  # no commanded transition: the drive moves on by itself (1, 14)
        if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
            return Command.SHUTDOWN
        return path_to(state, State.SWITCH_ON_DISABLED) or Command.SHUTDOWN
    if target is State.SWITCHED_ON:
        if state is State.OPERATION_ENABLED:
            return Command.DISABLE_OPERATION
        if state is State.READY_TO_SWITCH_ON:
            return Command.SWITCH_ON
        return path_to(state, State.READY_TO_SWITCH_ON)
    raise ValueError(f"{target.label} cannot be commanded")


class QuickStop(IntEnum):
    """0x605A quick stop option codes."""

    DISABLE = 0
    SLOW_DOWN = 1
    QUICK_STOP_RAMP = 2
    CURRENT_LIMIT = 3
    VOLTAGE_LIMIT = 4
    SLOW_DOWN_STAY = 5
    QUICK_STOP_RAMP_STAY = 6
    CURRENT_LIMIT_STAY = 7
    VOLTAGE_LIMIT_STAY = 8

    @property
    def stays(self) -> bool:
        """Options 5-8 stay in QUICK STOP ACTIVE after the stop (transition 16 allowed)."""
        return self >= 5


class Mode(IntEnum):
    """0x6060 modes of operation this drive supports."""

    NO_MODE = 0
    CSP = 8
    CST = 10


SUPPORTED_MODE_BITS = {Mode.CSP: 1 << 7, Mode.CST: 1 << 9}  # 0x6502 bits
