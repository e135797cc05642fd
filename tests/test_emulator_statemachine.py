"""Every transition of the CiA 402 power state machine: as a table, and through the bus."""

from __future__ import annotations

import itertools

import pytest
from test_emulator_support import Rig

from drive_emulator.cia402 import PowerStateMachine
from protocol.cia402 import TRANSITIONS, Command, QuickStop, State, command_word, decode_state

S = State
COMMANDED = [t for t in TRANSITIONS if t.command is not None]


def _machine(state: State, option: QuickStop = QuickStop.QUICK_STOP_RAMP) -> PowerStateMachine:
    sm = PowerStateMachine()
    sm.boot()
    sm.state = state
    sm.quick_stop_option = option
    return sm


@pytest.mark.parametrize("t", COMMANDED, ids=lambda t: f"{t.number}-{t.command.name}")
def test_commanded_transition_table(t: object) -> None:
    assert t.command is not None and t.source is not None  # type: ignore[attr-defined]
    option = QuickStop.QUICK_STOP_RAMP_STAY if t.number == 16 else QuickStop.QUICK_STOP_RAMP
    sm = _machine(t.source, option)  # type: ignore[attr-defined]
    assert sm.controlword(command_word(t.command)) == t.number  # type: ignore[attr-defined]
    assert sm.state is t.target  # type: ignore[attr-defined]
    assert decode_state(sm.statusword_bits()) is t.target  # type: ignore[attr-defined]


def test_commands_without_a_transition_change_nothing() -> None:
    allowed = {(t.source, t.command) for t in COMMANDED}
    # commands that share a bit pattern count as allowed if either is
    twins = {Command.SWITCH_ON: Command.DISABLE_OPERATION, Command.DISABLE_OPERATION:
             Command.SWITCH_ON, Command.ENABLE_OPERATION: Command.SWITCH_ON_ENABLE,
             Command.SWITCH_ON_ENABLE: Command.ENABLE_OPERATION}
    checked = 0
    for state, cmd in itertools.product(State, Command):
        if (state, cmd) in allowed or (state, twins.get(cmd)) in allowed:
            continue
        for option in (QuickStop.QUICK_STOP_RAMP, QuickStop.QUICK_STOP_RAMP_STAY):
            sm = _machine(state, option)
            if state is S.QUICK_STOP_ACTIVE and option.stays and cmd in (
                    Command.ENABLE_OPERATION, Command.SWITCH_ON_ENABLE):
                continue
            assert sm.controlword(command_word(cmd)) == 0, (state, cmd, option)
            assert sm.state is state
            checked += 1
    assert checked > 60


def test_internal_transitions() -> None:
    sm = PowerStateMachine()
    assert sm.state is S.NOT_READY_TO_SWITCH_ON
    assert sm.boot() == 1 and sm.state is S.SWITCH_ON_DISABLED
    for state in State:
        sm = _machine(state)
        if state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
            assert sm.fault() == 0
        else:
            assert sm.fault() == 13 and sm.state is S.FAULT_REACTION_ACTIVE
            assert sm.powered_at_fault == (state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE))
            assert sm.fault_reaction_done() == 14 and sm.state is S.FAULT
    for option in QuickStop:
        sm = _machine(S.QUICK_STOP_ACTIVE, option)
        assert sm.quick_stop_done() == (0 if option.stays else 12)


def test_fault_reset_needs_a_rising_edge_of_bit7() -> None:
    sm = _machine(S.FAULT)
    sm.controlword(0x0080)  # edge, but the cause is still there
    sm.state = S.FAULT
    assert sm.controlword(0x0080, fault_cleared=False) == 0
    assert sm.controlword(0x0080) == 0  # bit 7 held high: no edge
    assert sm.controlword(0x000F) == 0 and sm.state is S.FAULT  # enable does nothing in FAULT
    assert sm.controlword(0x008F) == 15 and sm.state is S.SWITCH_ON_DISABLED
    assert sm.controlword(0x008F) == 0  # bit 7 set: no command at all
    assert sm.controlword(0x0006) == 2


def test_quick_stop_option_0_disables_at_once() -> None:
    sm = _machine(S.OPERATION_ENABLED, QuickStop.DISABLE)
    assert sm.controlword(0x0002) == 12 and sm.state is S.SWITCH_ON_DISABLED


# ---------------------------------------------------------------------- through the bus
def _cw(rig: Rig, word: int, node: int = 1) -> None:
    rig.write(node, 0x6040, 0, word, "u16")


def _reach(rig: Rig, state: State, option: int = 6) -> None:
    rig.write(1, 0x605A, 0, option, "i16")
    rig.write(1, 0x6060, 0, 10, "i8")
    if state is S.SWITCH_ON_DISABLED:
        return
    if state is S.FAULT:
        rig.write(1, 0x2000, 1, 0x4310, "u16")
        return
    _cw(rig, 0x06)
    if state is S.READY_TO_SWITCH_ON:
        return
    _cw(rig, 0x07)
    if state is S.SWITCHED_ON:
        return
    _cw(rig, 0x0F)
    if state is S.OPERATION_ENABLED:
        return
    if state is S.FAULT_REACTION_ACTIVE:
        rig.write(1, 0x6071, 0, 600, "i16")  # spin axis 1 up, then fault it
        rig.sync(200)
        rig.write(1, 0x2000, 1, 0x8400, "u16")
        return
    assert state is S.QUICK_STOP_ACTIVE
    rig.write(1, 0x6071, 0, 600, "i16")
    rig.sync(200)
    _cw(rig, 0x02)


BUS_CASES = [
    (S.SWITCH_ON_DISABLED, lambda r: _cw(r, 0x06), S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, lambda r: _cw(r, 0x07), S.SWITCHED_ON, 3),
    (S.SWITCHED_ON, lambda r: _cw(r, 0x0F), S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, lambda r: _cw(r, 0x07), S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, lambda r: _cw(r, 0x06), S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, lambda r: _cw(r, 0x00), S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, lambda r: _cw(r, 0x02), S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, lambda r: _cw(r, 0x06), S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, lambda r: _cw(r, 0x00), S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, lambda r: _cw(r, 0x00), S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, lambda r: _cw(r, 0x02), S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, lambda r: _cw(r, 0x02), S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, lambda r: _cw(r, 0x00), S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, lambda r: _cw(r, 0x0F), S.OPERATION_ENABLED, 16),
    (S.OPERATION_ENABLED, lambda r: r.write(1, 0x2000, 1, 0x4310, "u16"),
     S.FAULT_REACTION_ACTIVE, 13),
    (S.SWITCH_ON_DISABLED, lambda r: r.write(1, 0x2000, 1, 0x8611, "u16"), S.FAULT, 14),
    (S.FAULT_REACTION_ACTIVE, lambda r: r.sync(600), S.FAULT, 14),
    (S.FAULT, lambda r: (_cw(r, 0x00), _cw(r, 0x80)), S.SWITCH_ON_DISABLED, 15),
]


@pytest.mark.parametrize("source, act, target, number", BUS_CASES,
                         ids=[f"{c[3]}-{c[0].name}" for c in BUS_CASES])
def test_transition_through_the_bus(source: State, act: object, target: State,
                                    number: int) -> None:
    with Rig() as rig:
        _reach(rig, source)
        node = rig.emu.nodes[1]
        if source is S.OPERATION_ENABLED and target is S.FAULT_REACTION_ACTIVE:
            rig.write(1, 0x6071, 0, 600, "i16")
            rig.sync(200)  # moving, so the fault reaction has something to brake
        assert decode_state(rig.statusword(1)) is source
        act(rig)  # type: ignore[operator]
        assert decode_state(rig.statusword(1)) is target
        assert number in node.transitions[-2:]
        if target is S.FAULT_REACTION_ACTIVE:
            assert abs(rig.emu.plant.qd[0]) > 0.05  # still braking


def test_quick_stop_ramp_ends_in_switch_on_disabled_for_options_1_to_4() -> None:
    for option in (1, 2, 3, 4):
        with Rig() as rig:
            _reach(rig, S.QUICK_STOP_ACTIVE, option=option)
            assert rig.emu.nodes[1].state is S.QUICK_STOP_ACTIVE
            speed = abs(rig.emu.plant.qd[0])
            assert speed > 0.5
            n = 0
            while rig.emu.nodes[1].state is S.QUICK_STOP_ACTIVE and n < 2000:
                rig.sync()
                n += 1
            assert rig.emu.nodes[1].state is S.SWITCH_ON_DISABLED
            assert rig.emu.nodes[1].transitions[-1] == 12
            assert n < 500  # it stopped (standstill window), not timed out (0x2020:5)
            assert abs(rig.emu.plant.qd[0]) < 0.1
            if option == 1:
                slow = n
            elif option == 2:
                assert n < slow  # the slow-down ramp brakes with less torque


def test_quick_stop_stay_options_hold_in_quick_stop_active() -> None:
    with Rig() as rig:
        _reach(rig, S.QUICK_STOP_ACTIVE, option=6)
        rig.sync(800)
        assert rig.emu.nodes[1].state is S.QUICK_STOP_ACTIVE
        sw = rig.statusword(1)
        assert sw & 0x0400  # target reached: the ramp stopped the axis
        assert not sw & 0x0020  # quick stop bit is active low
