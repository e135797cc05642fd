"""CiA 402 power state machine against the standard's own tables, typed here.

The oracle is IEC 61800-7-201 / CiA 402 part 2 as printed (statusword table "state coding",
controlword table "device control commands", the state machine figure with transitions 0-16),
NOT ``protocol.cia402``: that table is what the emulator and ``path_to`` are built from, so a
test against it checks nothing. Each part below is asserted three ways:

- against ``protocol.cia402`` (``decode_state``, ``decode_command``, ``command_word``,
  ``TRANSITIONS``, ``path_to``), over every 16-bit statusword and every controlword;
- against the emulator on a python-can ``virtual`` bus: every transition of the standard
  commanded by its own controlword, the resulting statusword decoded with the standard's
  pattern, and every (state, command) pair the standard gives no transition left unchanged;
- with python-canopen's ``BaseNode402`` (a state machine nobody here wrote) walking the
  emulator, served in its own thread, through every reachable state and every transition of
  the library's own table (tests/test_emulator_conformance.py covers its PDO set-up, EMCY and
  fault reset; this covers the state graph).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402, State402
from test_emulator_support import Rig

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.sensors import SensorConfig
from protocol.cia402 import (
    TRANSITIONS,
    Command,
    State,
    command_word,
    decode_command,
    decode_state,
    path_to,
)
from protocol.eds import EDS_PATH

# ------------------------------------------------------------------ the standard, as printed
NRTSO, SOD, RTSO = "NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON"
SO, OE, QSA = "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE"
FRA, FAULT = "FAULT REACTION ACTIVE", "FAULT"

# Statusword, bit 15 ... bit 0 ("x": irrelevant for the state). Bits 0-3: ready to switch on,
# switched on, operation enabled, fault; 4: voltage enabled; 5: quick stop; 6: switch on
# disabled.
STATUSWORD = {
    NRTSO: "xxxx xxxx x0xx 0000",
    SOD: "xxxx xxxx x1xx 0000",
    RTSO: "xxxx xxxx x01x 0001",
    SO: "xxxx xxxx x01x 0011",
    OE: "xxxx xxxx x01x 0111",
    QSA: "xxxx xxxx x00x 0111",
    FRA: "xxxx xxxx x0xx 1111",
    FAULT: "xxxx xxxx x0xx 1000",
}

# Controlword commands: bit 7 (fault reset), 3 (enable operation), 2 (quick stop, active
# low), 1 (enable voltage), 0 (switch on). Fault reset is the 0 -> 1 edge of bit 7.
CONTROLWORD = {
    "shutdown": "0 x 1 1 0",
    "switch on": "0 0 1 1 1",
    "switch on + enable operation": "0 1 1 1 1",
    "disable voltage": "0 x x 0 x",
    "quick stop": "0 x 0 1 x",
    "disable operation": "0 0 1 1 1",
    "enable operation": "0 1 1 1 1",
}
CW_BITS = (7, 3, 2, 1, 0)
# The word a master sends for each command (the 'x' bits zero), typed, not computed.
CW_WORD = {"shutdown": 0x0006, "switch on": 0x0007, "switch on + enable operation": 0x000F,
           "disable voltage": 0x0000, "quick stop": 0x0002, "disable operation": 0x0007,
           "enable operation": 0x000F}

# Transitions 1-16 (0, power on -> NOT READY TO SWITCH ON, is not observable on the bus):
# (number, from, to, command or None for an internal event). Transition 13 is from any state.
STANDARD = [
    (1, NRTSO, SOD, None),
    (2, SOD, RTSO, "shutdown"),
    (3, RTSO, SO, "switch on"),
    (4, SO, OE, "enable operation"),
    (5, OE, SO, "disable operation"),
    (6, SO, RTSO, "shutdown"),
    (7, RTSO, SOD, "disable voltage"),
    (7, RTSO, SOD, "quick stop"),
    (8, OE, RTSO, "shutdown"),
    (9, OE, SOD, "disable voltage"),
    (10, SO, SOD, "disable voltage"),
    (10, SO, SOD, "quick stop"),
    (11, OE, QSA, "quick stop"),
    (12, QSA, SOD, "disable voltage"),
    (12, QSA, SOD, None),  # quick stop completed, option codes 1-4
    (13, "any", FRA, None),  # a fault
    (14, FRA, FAULT, None),  # fault reaction completed
    (15, FAULT, SOD, "fault reset"),
    (16, QSA, OE, "enable operation"),  # option codes 5-8
    (34, RTSO, OE, "switch on + enable operation"),  # 3 and 4 in one word (drive option)
]
COMMANDED = [t for t in STANDARD if t[3] is not None]


def _pattern(text: str, bits: tuple[int, ...] | None = None) -> tuple[int, int]:
    """(mask, value) of a pattern string, most significant bit first; spaces ignored."""
    chars = text.replace(" ", "")
    positions = bits if bits is not None else tuple(range(len(chars) - 1, -1, -1))
    assert len(positions) == len(chars)
    mask = value = 0
    for bit, ch in zip(positions, chars, strict=True):
        if ch != "x":
            mask |= 1 << bit
            value |= (ch == "1") << bit
    return mask, value


SW_PATTERN = {s: _pattern(p) for s, p in STATUSWORD.items()}
CW_PATTERN = {c: _pattern(p, CW_BITS) for c, p in CONTROLWORD.items()}


def standard_state(statusword: int) -> str | None:
    hits = [s for s, (m, v) in SW_PATTERN.items() if statusword & m == v]
    assert len(hits) <= 1, (hex(statusword), hits)
    return hits[0] if hits else None


def standard_next(state: str, command: str) -> str | None:
    """The standard's target of ``command`` in ``state`` (None: no transition)."""
    for _n, src, dst, cmd in STANDARD:
        if src == state and cmd == command:
            return dst
    return None


# Names of protocol.cia402 members for the standard's words (the mapping is the only thing
# taken from the module's side).
P_STATE = {State.NOT_READY_TO_SWITCH_ON: NRTSO, State.SWITCH_ON_DISABLED: SOD,
           State.READY_TO_SWITCH_ON: RTSO, State.SWITCHED_ON: SO,
           State.OPERATION_ENABLED: OE, State.QUICK_STOP_ACTIVE: QSA,
           State.FAULT_REACTION_ACTIVE: FRA, State.FAULT: FAULT}
P_COMMAND = {Command.SHUTDOWN: "shutdown", Command.SWITCH_ON: "switch on",
             Command.SWITCH_ON_ENABLE: "switch on + enable operation",
             Command.DISABLE_VOLTAGE: "disable voltage", Command.QUICK_STOP: "quick stop",
             Command.DISABLE_OPERATION: "disable operation",
             Command.ENABLE_OPERATION: "enable operation", Command.FAULT_RESET: "fault reset"}
S_STATE = {v: k for k, v in P_STATE.items()}


# ------------------------------------------------------------------ against protocol.cia402
def test_every_statusword_decodes_to_the_standards_state() -> None:
    for word in range(0x10000):
        want = standard_state(word)
        got = decode_state(word)
        assert (P_STATE[got] if got is not None else None) == want, hex(word)
    # Every state is reachable from some word (none of the eight patterns is dead).
    assert {standard_state(w) for w in range(0x80)} == set(STATUSWORD) | {None}


def test_every_controlword_decodes_to_the_standards_commands() -> None:
    for word in range(0x200):  # bits 0-8 (8: halt, not a device control command)
        want = {c for c, (m, v) in CW_PATTERN.items() if word & m == v}
        if word & 0x80:
            want = {"fault reset"}  # bit 7 set: a fault reset request, nothing else
        assert {P_COMMAND[c] for c in decode_command(word)} == want, hex(word)


def test_canonical_command_words_are_the_standards() -> None:
    for cmd, name in P_COMMAND.items():
        if name == "fault reset":
            assert command_word(cmd) & 0x80  # the word after the 0 -> 1 edge of bit 7
            continue
        assert command_word(cmd) == CW_WORD[name], name
        mask, value = CW_PATTERN[name]
        assert CW_WORD[name] & mask == value  # the typed word matches the typed pattern


def test_transition_table_is_the_standards() -> None:
    ours = set()
    for t in TRANSITIONS:
        src = P_STATE[t.source] if t.source is not None else "any"
        cmd = P_COMMAND[t.command] if t.command is not None else None
        number = 34 if cmd == "switch on + enable operation" else t.number
        ours.add((number, src, P_STATE[t.target], cmd))
    assert ours == set(STANDARD)


@pytest.mark.parametrize("start", list(STATUSWORD))
@pytest.mark.parametrize("target", [OE, SO, RTSO, SOD])
def test_path_to_follows_the_standards_transitions(target: str, start: str) -> None:
    """From every state, sending what path_to says (and waiting out the internal transitions
    1 and 14 where it says nothing) reaches the target by the standard's own table."""
    state, steps = start, 0
    while state != target:
        cmd = path_to(S_STATE[state], S_STATE[target])
        if cmd is None:
            auto = {NRTSO: SOD, FRA: FAULT}
            assert state in auto, (start, target, state)
            state = auto[state]
        else:
            nxt = standard_next(state, P_COMMAND[cmd])
            assert nxt is not None, (start, target, state, P_COMMAND[cmd])
            state = nxt
        steps += 1
        assert steps <= 5, (start, target)
    assert path_to(S_STATE[target], S_STATE[target]) is None


# ------------------------------------------------------------------ the emulator on the bus
def _cw(rig: Rig, word: int) -> None:
    rig.write(1, 0x6040, 0, word, "u16")


def _bus_state(rig: Rig) -> str | None:
    return standard_state(rig.statusword(1))


def _reach(rig: Rig, state: str, option: int) -> None:
    """Walk node 1 to ``state`` with the standard's words (quick stop option ``option``)."""
    rig.write(1, 0x605A, 0, option, "i16")
    rig.write(1, 0x6060, 0, 10, "i8")  # CST
    assert _bus_state(rig) == SOD  # transition 1 happened at boot
    if state == FAULT:
        rig.write(1, 0x2000, 1, 0x4310, "u16")  # injected drive fault (13, 14 at rest)
    elif state != SOD:
        for cmd in ("shutdown", "switch on", "enable operation"):
            _cw(rig, CW_WORD[cmd])
            if _bus_state(rig) == state:
                break
        if state == QSA:
            _cw(rig, CW_WORD["quick stop"])
    assert _bus_state(rig) == state


@pytest.mark.parametrize("t", COMMANDED, ids=lambda t: f"{t[0]}-{t[3]}")
def test_emulator_takes_every_commanded_transition_of_the_standard(
        t: tuple[int, str, str, str]) -> None:
    number, src, dst, cmd = t
    with Rig() as rig:
        _reach(rig, src, 6)  # option 6 (stay in QUICK STOP ACTIVE): 16 is allowed
        if cmd == "fault reset":
            _cw(rig, 0x0000)
            _cw(rig, 0x0080)  # the 0 -> 1 edge of bit 7
        else:
            _cw(rig, CW_WORD[cmd])
        assert _bus_state(rig) == dst, (number, src, cmd)
        if number != 34:
            assert number in rig.emu.nodes[1].transitions[-2:]


def test_emulator_ignores_every_command_the_standard_gives_no_transition() -> None:
    reachable = (SOD, RTSO, SO, OE, QSA, FAULT)
    checked = 0
    for state, cmd in itertools.product(reachable, CW_WORD):
        if standard_next(state, cmd) is not None:
            continue
        # Words shared by two commands: the other one's transition applies.
        twin = {"switch on": "disable operation", "disable operation": "switch on",
                "enable operation": "switch on + enable operation",
                "switch on + enable operation": "enable operation"}.get(cmd)
        if twin is not None and standard_next(state, twin) is not None:
            continue
        with Rig() as rig:
            _reach(rig, state, 6)
            _cw(rig, CW_WORD[cmd])
            assert _bus_state(rig) == state, (state, cmd)
        checked += 1
    # Counted by hand from the standard's table: 6 in SWITCH ON DISABLED, 1 in READY TO
    # SWITCH ON, 2 in SWITCHED ON, 2 in OPERATION ENABLED, 4 in QUICK STOP ACTIVE, 7 in FAULT.
    assert checked == 22


def test_emulator_internal_transitions_12_13_14() -> None:
    # 12 without a command: quick stop option 2 (ramp) ends in SWITCH ON DISABLED at standstill.
    with Rig() as rig:
        _reach(rig, OE, 2)
        rig.write(1, 0x6071, 0, 600, "i16")
        rig.sync(200)  # moving
        _cw(rig, CW_WORD["quick stop"])
        assert _bus_state(rig) == QSA
        for _ in range(2000):
            rig.sync()
            if _bus_state(rig) != QSA:
                break
        assert _bus_state(rig) == SOD and rig.emu.nodes[1].transitions[-1] == 12
    # 13 then 14: a fault while moving shows FAULT REACTION ACTIVE until the brake is done.
    with Rig() as rig:
        _reach(rig, OE, 2)
        rig.write(1, 0x6071, 0, 600, "i16")
        rig.sync(200)
        rig.write(1, 0x2000, 1, 0x4310, "u16")
        assert _bus_state(rig) == FRA
        rig.sync(600)
        assert _bus_state(rig) == FAULT
        assert rig.emu.nodes[1].transitions[-2:] == [13, 14]


# ------------------------------------------------------------------ python-canopen BaseNode402
@pytest.fixture()
def node402() -> Iterator[tuple[BaseNode402, DriveEmulator]]:
    """Node 1 served in its own thread; BaseNode402 by SDO only (no PDOs mapped)."""
    ch = f"standard-402-{id(object()):x}"
    net = canopen.Network()
    net.connect(interface="virtual", channel=ch)
    emu = DriveEmulator(can.Bus(interface="virtual", channel=ch),
                        EmulatorConfig(nodes=(1,), period=0.01, sensors=SensorConfig(dt=0.01)))
    stop = threading.Event()
    thread = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    thread.start()
    node = BaseNode402(1, str(EDS_PATH))
    net.add_node(node)
    try:
        node.sdo[0x605A].raw = 6  # quick stop, then stay: QUICK STOP ACTIVE -> OE (16)
        node.sdo[0x6060].raw = 10
        yield node, emu
    finally:
        stop.set()
        thread.join()
        net.disconnect()
        emu.bus.shutdown()


def _wait(cond: Callable[[], bool], timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_basenode402_walks_every_transition_of_its_own_table(
        node402: tuple[BaseNode402, DriveEmulator]) -> None:
    node, emu = node402
    assert node.state == SOD
    commanded = {k: v for k, v in State402.TRANSITIONTABLE.items()
                 if k[0] not in ("START", NRTSO, FRA)}
    assert len(commanded) == 13  # the library's commanded transitions (2-12, 15, 16)
    seen = set()
    for (src, dst), _word in sorted(commanded.items()):
        if src == FAULT:
            node.sdo[0x2000][1].raw = 0x4310
            assert _wait(lambda: node.state == FAULT)
        else:
            node.state = src  # the library's own path
        assert standard_state(node.statusword) == src
        before = len(emu.nodes[1].transitions)
        node.state = dst  # one transition of the library's table
        assert node.state == dst and standard_state(node.sdo[0x6041].raw) == dst, (src, dst)
        # ... taken directly, as the standard's numbered transition (no detour, no retry)
        want = {n for n, a, b, c in COMMANDED if (a, b) == (src, dst) and n != 34}
        assert emu.nodes[1].transitions[before:] in ([n] for n in want), (src, dst)
        seen.add(src)
        seen.add(dst)
    assert seen == {SOD, RTSO, SO, OE, QSA, FAULT}  # every state a master can reach
    assert emu.internal_errors == 0
