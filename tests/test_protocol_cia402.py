"""CiA 402 words as data: state masks (per state, not one mask for all) and command patterns."""

from __future__ import annotations

import pytest

from protocol.cia402 import (
    COMMAND_PATTERNS,
    STATE_PATTERNS,
    TRANSITIONS,
    Command,
    State,
    decode_command,
    decode_state,
    path_to,
)


def test_canonical_words_decode_to_their_states() -> None:
    canonical = {0x0000: State.NOT_READY_TO_SWITCH_ON, 0x0040: State.SWITCH_ON_DISABLED,
                 0x0021: State.READY_TO_SWITCH_ON, 0x0023: State.SWITCHED_ON,
                 0x0027: State.OPERATION_ENABLED, 0x0007: State.QUICK_STOP_ACTIVE,
                 0x000F: State.FAULT_REACTION_ACTIVE, 0x0008: State.FAULT}
    for word, state in canonical.items():
        assert decode_state(word) is state
        assert decode_state(word | 0x0200 | 0x0010) is state  # remote, voltage enabled


def test_free_bit5_does_not_change_the_state() -> None:
    # SWITCH ON DISABLED and FAULT leave bit 5 free: drives report e.g. 0x0260 / 0x0238.
    for word, state in ((0x0260, State.SWITCH_ON_DISABLED), (0x0238, State.FAULT),
                        (0x0020, State.NOT_READY_TO_SWITCH_ON),
                        (0x002F, State.FAULT_REACTION_ACTIVE)):
        assert decode_state(word) is state
        # One 0x6F mask for all states (a well-known sample's shortcut) reads them as nothing:
        assert all(word & 0x6F != v for _m, v in STATE_PATTERNS.values())


def test_no_statusword_matches_two_states() -> None:
    for word in range(0x80):
        matches = [s for s, (m, v) in STATE_PATTERNS.items() if word & m == v]
        assert len(matches) <= 1, (hex(word), matches)


@pytest.mark.parametrize("word, expected", [
    (0x0006, {Command.SHUTDOWN}),
    (0x0007, {Command.SWITCH_ON, Command.DISABLE_OPERATION}),
    (0x000F, {Command.SWITCH_ON_ENABLE, Command.ENABLE_OPERATION}),
    (0x0000, {Command.DISABLE_VOLTAGE}),
    (0x0004, {Command.DISABLE_VOLTAGE}),
    (0x0002, {Command.QUICK_STOP}),
    (0x000B, {Command.QUICK_STOP}),
    (0x0080, {Command.FAULT_RESET}),
    (0x008F, {Command.FAULT_RESET}),
    (0x010F, {Command.SWITCH_ON_ENABLE, Command.ENABLE_OPERATION}),  # halt bit is not a command
])
def test_command_patterns(word: int, expected: set[Command]) -> None:
    assert set(decode_command(word)) == expected


def test_canonical_command_words_match_their_own_pattern() -> None:
    for cmd, (mask, value, word) in COMMAND_PATTERNS.items():
        assert word & mask == value, cmd


def test_transition_table_covers_1_to_16() -> None:
    assert {t.number for t in TRANSITIONS} == set(range(1, 17))


@pytest.mark.parametrize("start, target, first", [
    (State.SWITCH_ON_DISABLED, State.OPERATION_ENABLED, Command.SHUTDOWN),
    (State.FAULT, State.OPERATION_ENABLED, Command.FAULT_RESET),
    (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED, Command.DISABLE_VOLTAGE),
    (State.OPERATION_ENABLED, State.SWITCHED_ON, Command.DISABLE_OPERATION),
    (State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE),
    (State.FAULT_REACTION_ACTIVE, State.OPERATION_ENABLED, None),
])
def test_path_to(start: State, target: State, first: Command | None) -> None:
    assert path_to(start, target) is first
