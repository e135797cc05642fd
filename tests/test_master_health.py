"""Drive health on the master, acted on: heartbeat consumer, TPDO1 freshness, EMCY, a drive that
restarts; quick stop and enable as non-blocking requests carried by the next cycles; the frame
tap; the drives following the master's cycle period; mode CSP with the drives' own cascade.
Lockstep on a python-can virtual bus against the real emulated drives (heartbeats on the SYNC
clock through ``lockstep_tick``)."""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable

import can
import pytest

from drive_emulator.cascade import SETTLING_TIME
from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.fieldbus import Cia402Master, MasterConfig
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.hardware import Cause, CauseKind
from gimbal_rt.model import Plant
from protocol.cia301 import NmtState
from protocol.cia402 import Mode, State

from helpers.bus import virtual_bus

pytestmark = pytest.mark.usefixtures("close_virtual_buses")


def _rig(channel: str, cfg: EmulatorConfig | None = None, mcfg: MasterConfig | None = None,
         brake: bool = True) -> tuple[Cia402Master, DriveEmulator]:
    emu = DriveEmulator(virtual_bus(channel), cfg)
    for node in emu.nodes.values():  # brake False: holding torque 0, the walk runs free
        node.v[node.S_BRAKE_T] = node.v[node.S_BRAKE_T] if brake else 0

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()
    master = Cia402Master(mcfg, bus=virtual_bus(channel), pump=pump, report=None)
    master.start()
    return master, emu


def _cycle(master: Cia402Master, n: int = 1) -> None:
    for _ in range(n):
        master.sync()
        master.send_torques((0.0, 0.0, 0.0))


def test_healthy_drives_stay_healthy_with_heartbeats() -> None:
    master, emu = _rig("h-ok")
    _cycle(master, 1000)  # 1 s: ten heartbeats per node
    assert master.health() is None and master.enabled
    assert master.drive_states() == ("OPERATION ENABLED",) * 3
    assert master.missed == 0


def test_heartbeat_lost_after_three_producer_times() -> None:
    master, emu = _rig("h-hb")
    _cycle(master, 50)
    master.sdo_write(2, 0x1017, 0, 0)  # node 2 stops producing (as if its CPU hung)
    k0 = master.k
    while master.health() is None and master.k - k0 < 1000:
        _cycle(master)
    # last heartbeat at most 100 ms before k0; loss declared past 3 x 100 ms after it
    assert 200 <= master.k - k0 <= 301, master.k - k0
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.HEARTBEAT_LOST, 2)
    assert str(cause).startswith("node 2: heartbeat lost (none for 30")
    assert str(cause).endswith("producer time 100 ms)")
    # its last statusword says nothing any more: unknown, not "OPERATION ENABLED"
    assert master.drive_states() == ("OPERATION ENABLED", "UNKNOWN (heartbeat lost)",
                                      "OPERATION ENABLED")
    assert not master.enabled
    master.sdo_write(2, 0x1017, 0, 100)  # it speaks again: its state is known again
    _cycle(master, 150)
    assert master.drive_states()[1] != "UNKNOWN (heartbeat lost)"


def test_start_without_enable_then_enable_walks_in_the_cycles() -> None:
    """start(enable=False): drives up and disabled (no SYNC needed meanwhile); enable() walks
    them to OPERATION ENABLED with the following cycles' sync / send_torques."""
    emu = DriveEmulator(virtual_bus("h-boot"))

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()
    master = Cia402Master(bus=virtual_bus("h-boot"), pump=pump, report=None)
    master.start(enable=False)
    assert not master.enabled and master.health() is None
    _cycle(master, 5)
    assert set(emu.nmt_states().values()) == {NmtState.OPERATIONAL}
    assert not master.enabled  # nothing walks until asked
    master.enable()
    k = 0
    while not master.enabled and k < 60:
        _cycle(master)
        k += 1
    # three transitions, each seen through TPDO2 (10 ms inhibit): 26 cycles measured
    assert master.enabled and 3 <= k <= 52, k
    assert master.drive_states() == ("OPERATION ENABLED",) * 3


def _lagging_rig(channel: str, late: Callable[[int], frozenset[int]]) -> Cia402Master:
    """Master and emulated drives on two virtual channels, a relay between them that holds the
    TPDO1s of the nodes ``late(n)`` back by one SYNC at the n-th SYNC after enable() (a drive
    process answering late: its TPDO1 carries the SYNC before the master's last, stale); the
    TPDO2 statuswords pass at once, as everything else does. First walk's grace 0.2 s."""
    emu = DriveEmulator(virtual_bus(channel + "-drives"))
    to_drives = virtual_bus(channel + "-drives")
    to_master = virtual_bus(channel)
    held: list[can.Message] = []
    syncs = [-1]  # SYNCs since enable() (-1: start-up)

    def pump() -> None:
        while held:
            to_master.send(held.pop(0))
        while (m := to_master.recv(0.0)) is not None:
            to_drives.send(m)
        emu.poll()
        emu.lockstep_tick()
        cobs = {0x180 + node for node in late(syncs[0])} if syncs[0] >= 0 else set()
        while (m := to_drives.recv(0.0)) is not None:
            if m.arbitration_id in cobs:
                held.append(m)
            else:
                to_master.send(m)
        if syncs[0] >= 0:
            syncs[0] += 1
    master = Cia402Master(MasterConfig(enable_grace=0.2), bus=virtual_bus(channel), pump=pump,
                          report=None)
    master.start(enable=False)
    syncs[0] = 0
    master.enable()
    return master


def _cycles_until_a_cause(master: Cia402Master, most: int = 2000) -> tuple[int, Cause | None]:
    """Cycles until the master has a cause (at most ``most``), the walk never ended meanwhile."""
    k = 0
    while master.health() is None and k < most:
        _cycle(master)
        k += 1
        assert not master.enabled, k
    return k, master.health()


def test_the_walk_ends_only_with_every_drives_tpdo1_of_the_cycle() -> None:
    """A drive whose TPDO2 says OPERATION ENABLED while its TPDO1s answer the SYNC before
    (stale): the walk goes on, within the first walk's grace (0.2 s here) no cause; once the
    TPDO1s are current again it ends, healthy. (The walk used to end on the statusword alone,
    and the TPDO1 run the grace had tolerated was the cause in the next cycle.)"""
    lag = 120  # SYNCs: longer than the walk (~26 cycles), shorter than the grace
    master = _lagging_rig("h-lag", lambda n: frozenset({1}) if n < lag else frozenset())
    for k in range(lag):
        _cycle(master)
        assert master.health() is None, (k, master.health())
        assert not master.enabled, k
    assert master.drive_states() == ("OPERATION ENABLED",) * 3  # the statuswords say so
    assert master.fresh == [False, True, True]
    _cycle(master, 2)
    assert master.enabled and master.health() is None


def test_a_drive_whose_tpdo1_stays_stale_is_found_at_the_graces_end() -> None:
    """The same drive lagging for good: no walk's end, and at the grace's end (0.2 s, 200
    cycles) the run of missing TPDO1s is the cause, naming the node."""
    k, cause = _cycles_until_a_cause(_lagging_rig("h-lag2", lambda n: frozenset({1})))
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.TPDO_MISSING, 1)
    assert k == 200, k  # the grace: ceil(0.2 s / 1 ms)


def test_a_walk_that_never_has_every_tpdo1_at_once_fails_at_its_timeout() -> None:
    """Nodes 1 and 2 late on alternate SYNCs: no run reaches max_missed (3), no cycle has all
    three positions; the walk fails at enable_timeout (1 s) naming a node that was late."""
    k, cause = _cycles_until_a_cause(_lagging_rig("h-lag3", lambda n: frozenset({1 + n % 2})))
    assert cause is not None and cause.kind is CauseKind.ENABLE_FAILED, cause
    assert k == 1000, k  # enable_timeout: 1 s of 1 ms cycles
    assert re.fullmatch(r"node [12], enable: OPERATION ENABLED, but its TPDO1 of the cycle "
                        r"\(0x6064:00 Position actual\) not received after 1 s", str(cause))


def test_three_tpdo1_missing_in_a_row() -> None:
    master, emu = _rig("h-tpdo")
    master.sdo_write(3, 0x1800, 1, 0x80000183)  # node 3's TPDO1 invalid: no more measurements
    _cycle(master)
    assert master.fresh == [True, True, False] and master.health() is None
    _cycle(master)
    assert master.health() is None
    _cycle(master)
    cause = master.health()
    assert cause is not None
    assert (cause.kind, cause.node, cause.count) == (CauseKind.TPDO_MISSING, 3, 3)
    assert str(cause) == "node 3: 3 TPDO1 missing in a row"
    assert master.missed == 3


def test_emcy_is_the_cause_and_quick_stop_walks_every_axis_to_disabled() -> None:
    master, emu = _rig("h-qs", EmulatorConfig(q0=(0.0, 0.3, 0.0)))
    master.sdo_write(1, 0x2000, 1, 0x4310)
    _cycle(master)
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node, cause.code) == (CauseKind.EMCY, 1,
                                                                          0x4310)
    assert str(cause) == "node 1: EMCY 0x4310 (excess temperature, drive), error register 0x09"
    sent = emu.frames_in
    master.quick_stop()  # non-blocking: nothing on the bus yet
    assert emu.frames_in == sent and not master.enabled
    for _ in range(800):
        _cycle(master)
        if all(not n.sm.powered for n in emu.nodes.values()):
            break
    assert all(not n.sm.powered for n in emu.nodes.values())
    for n in (2, 3):  # quick stop (11), then the ramp's end (12) to SWITCH ON DISABLED
        assert emu.nodes[n].transitions[-2:] == [11, 12], emu.nodes[n].transitions
        assert emu.nodes[n].state is State.SWITCH_ON_DISABLED
    assert emu.nodes[1].state is State.FAULT
    _cycle(master, 20)  # TPDO2 on change, at most every 10 ms
    assert master.drive_states() == ("FAULT", "SWITCH ON DISABLED", "SWITCH ON DISABLED")
    # no motor torque (0x6077); what the plant gets is the holding brakes' (0x60FE:01 bit 0)
    assert all(n.v[n.S_TQA] == 0 and n.v[n.S_OUTPUTS] & 1 for n in emu.nodes.values())


def test_enable_reconfigures_a_drive_that_booted_again() -> None:
    master, emu = _rig("h-boot")
    _cycle(master, 5)
    emu.nodes[2].on_nmt(0x81)  # node 2 resets (power glitch): boot-up, defaults, pre-operational
    _cycle(master)
    assert master.health() is None  # judged by the next SYNCs: does it fall silent?
    _cycle(master)
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.BOOT_UP, 2)
    assert str(cause) == "node 2: boot-up seen (the drive restarted)"
    assert master.spoofed_boot == [0, 0, 0]
    master.quick_stop()
    _cycle(master, 300)
    assert emu.nodes[2].nmt == NmtState.PRE_OPERATIONAL
    master.enable()
    assert master.health() is None
    cycles = 0
    while not master.enabled and cycles < 200:
        _cycle(master)
        cycles += 1
    assert master.enabled, master.drive_states()
    assert 1 < cycles < 100
    node = emu.nodes[2]
    assert node.nmt == NmtState.OPERATIONAL and node.state is State.OPERATION_ENABLED
    assert node.store.get(0x6061) == Mode.CST and node.store.get(0x1006) == 1000
    _cycle(master, 3)
    assert master.fresh == [True, True, True] and master.health() is None


def test_a_statusword_that_leaves_operation_enabled_is_a_typed_cause() -> None:
    """A TPDO2 saying SWITCH ON DISABLED (CiA 402 statusword xxxx xxxx x1xx 0000: 0x0040) while
    enabled: the cause names the node and the state, its kind LEFT_ENABLED."""
    master, emu = _rig("h-left")
    _cycle(master, 5)
    spoof = virtual_bus("h-left")
    spoof.send(can.Message(arbitration_id=0x282, data=struct.pack("<Hh", 0x0040, 0),
                           is_extended_id=False))  # TPDO2 of node 2 (predefined set)
    _cycle(master)
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.LEFT_ENABLED, 2)
    assert str(cause) == ("node 2: drive left OPERATION ENABLED (SWITCH ON DISABLED, "
                          "statusword 0x0040)")
    assert not master.enabled


def test_a_re_configuration_that_fails_is_the_enable_failed_cause() -> None:
    """A drive that restarted as another device (0x1000 other than the EDS's 0x00020192):
    enable() re-identifies it, fails, and says so in enable_error and a typed cause."""
    master, emu = _rig("h-refail")
    _cycle(master, 5)
    emu.nodes[2].store.set_factory(0x1000, 0, 0x00020191)
    emu.nodes[2].on_nmt(0x81)  # node 2 restarts
    _cycle(master, 2)
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.BOOT_UP, 2)
    master.quick_stop()
    _cycle(master, 300)
    master.enable()
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node) == (CauseKind.ENABLE_FAILED, 2)
    assert str(cause) == master.enable_error == (
        "node 2, identify, 0x1000:00 Device type: the device says 0x00020191, the EDS "
        "0x00020192: not the drive the EDS describes")
    assert not master.enabled


def test_enable_with_a_drive_still_lost_keeps_the_cause() -> None:
    master, emu = _rig("h-lost")
    emu.nodes[1].on_nmt(0x02)  # node 1 NMT stopped: no PDOs, no SDO (a dead drive's silence)
    _cycle(master, 3)
    # stopped with its power stage on, the drive faults first (CiA 402 communication error)
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node, cause.code) == (CauseKind.EMCY, 1,
                                                                          0x8100)
    assert str(cause) == ("node 1: EMCY 0x8100 (left NMT operational with the power stage "
                          "on), error register 0x11")
    master.quick_stop()
    _cycle(master, 50)
    master.enable()
    _cycle(master, 3)
    cause = master.health()
    assert cause is not None
    assert (cause.kind, cause.node, cause.count) == (CauseKind.TPDO_MISSING, 1, 3)
    assert not master.enabled


def test_frame_tap_sees_every_frame() -> None:
    master, emu = _rig("h-tap")
    seen: list[tuple[int, bool]] = []
    hw = FieldbusHardware(master)
    hw.frame_tap = lambda t, cob, data, rx: seen.append((cob, rx))
    before = emu.frames_out
    hw.read(0)
    hw.write((0.1, 0.0, 0.0))
    tx = sorted(c for c, rx in seen if not rx)
    rx = [c for c, rx in seen if rx]
    assert tx == [0x080, 0x201, 0x202, 0x203]  # SYNC, then the three RPDO1s
    assert {0x181, 0x182, 0x183} <= set(rx)
    assert len(rx) == emu.frames_out - before  # every frame the drives sent, none twice
    hw.frame_tap = None
    hw.read(1)
    assert len(seen) == len(tx) + len(rx)


def test_drives_follow_the_masters_cycle_period() -> None:
    # the drives boot with a 1 ms period; the master runs at 4 ms and writes it to 0x1006
    master, emu = _rig("h-period", EmulatorConfig(q0=(0.1, 0.4, -0.2)),
                       MasterConfig(cycle=4e-3), brake=False)
    assert emu.period == 4e-3 and emu.plant.dt == 4e-3
    assert all(n.store.get(0x1006) == 4000 and n.cascade.dt == 4e-3 for n in emu.nodes.values())
    ref = Plant(q0=(0.1, 0.4, -0.2), dt=4e-3)  # 4 RK4 steps of 1 ms per period
    for _ in range(emu.plant.k):
        ref.step((0.0, 0.0, 0.0))
    assert ref.state == emu.plant.state
    tau = (0.5, -0.3, 0.01)
    applied = [round(t * 1e6 / 8300) * 8300 / 1e6 for t in tau]
    master.send_torques(tau)
    for _ in range(100):  # 0.4 s of simulated time
        master.sync()
        ref.step(applied)
        master.send_torques(tau)
    assert emu.plant.state == ref.state
    assert emu.sim_time == pytest.approx(emu.k * 4e-3, abs=1e-9)
    # the SYNC watchdog scales with the period: 1.5 x 4 ms
    node = emu.nodes[1]
    node._sync_seen = True  # a SYNC seen at the next tick's time
    node.tick(100.0)
    node.tick(100.0059)
    assert node.state is State.OPERATION_ENABLED
    node.tick(100.0061)
    assert node.fault_code == 0x8700


def test_csp_the_drives_cascade_closes_the_loop() -> None:
    master, emu = _rig("h-csp", EmulatorConfig(q0=(0.0, 0.3, 0.0)), MasterConfig(mode=Mode.CSP))
    hw = FieldbusHardware(master)
    assert hw.position_mode
    assert all(n.store.get(0x6061) == Mode.CSP for n in emu.nodes.values())
    assert [emu.nodes[n].rpdos[0].valid for n in (1, 2, 3)] == [False] * 3  # RPDO1 off
    assert [emu.nodes[n].rpdos[1].valid for n in (1, 2, 3)] == [True] * 3  # RPDO2 on
    q_start = list(emu.plant.state[:3])
    target = [0.05, 0.3, -0.04]
    n_cycles = round(SETTLING_TIME[0] * 1.2 / 1e-3)
    for _ in range(n_cycles):
        hw.read(0)
        hw.write_positions(target)
    assert master.health() is None
    s = emu.plant.state
    # kp = 4 / t_s: a first-order position loop settles to 2 % of the step in t_s (cascade.py)
    for i in range(3):
        step = target[i] - q_start[i]
        assert abs(s[i] - target[i]) <= 0.02 * abs(step) + 2e-4, (i, s[i])
    # the bus load table counts RPDO2 (6 bytes) instead of RPDO1 (4 bytes): 3 x 16 bits more
    assert master.load is not None
    assert master.load.cyclic_nominal == pytest.approx(0.625 + 3 * 16 * 1000 / 1e6, abs=1e-3)
    assert not math.isnan(hw.tau_actual[1])
