"""The service's CiA-402 master against the emulated drives: lockstep on one virtual bus, and
real time against a serving emulator. (The master never imports drive_emulator; the test does.)"""

from __future__ import annotations

import threading

import can
import pytest

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.sensors import SensorConfig
from gimbal_rt.fieldbus import Cia402Master, MasterConfig, MasterError
from gimbal_rt.hardware import CauseKind
from gimbal_rt.model import Plant
from protocol.bus import BusConfig
from protocol.cia402 import State

from helpers.bus import virtual_bus

pytestmark = pytest.mark.usefixtures("close_virtual_buses")


def _lockstep(channel: str, cfg: EmulatorConfig | None = None,
              mcfg: MasterConfig | None = None) -> tuple[Cia402Master, DriveEmulator, list[str]]:
    """Master and embedded emulator on one virtual channel, one thread: the master's waits
    run the emulator (``pump``)."""
    emu = DriveEmulator(virtual_bus(channel), cfg)
    printed: list[str] = []
    bus = virtual_bus(channel)

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()  # heartbeats on the SYNC clock
    master = Cia402Master(mcfg, bus=bus, pump=pump, report=printed.append)
    return master, emu, printed


def test_start_up_reads_scaling_maps_pdos_and_enables() -> None:
    master, emu, printed = _lockstep("fb-start")
    load = master.start()
    # SYNC 55 bits (its counter byte) + 3 RPDO1 79 + 3 TPDO1 111 per ms (CAN frame lengths)
    assert load.cyclic_nominal == pytest.approx(0.625)
    assert load.cyclic_worst == pytest.approx(0.755)
    assert "62.5 % nominal" in printed[0]
    for n in (1, 2, 3):
        assert master.state(n) is State.OPERATION_ENABLED
        assert emu.nodes[n].state is State.OPERATION_ENABLED
        sc = master.scaling[n]
        assert (sc.rated_torque_mnm, sc.counts_per_turn, sc.velocity_units_per_turn_s) == (
            8300, 2**18, 400_000)


def test_scaling_comes_from_the_drives_not_from_constants() -> None:
    cfg = EmulatorConfig(sensors=SensorConfig(position_counts_per_rev=2**20))
    master, emu, _ = _lockstep("fb-scaling", cfg)
    master.start()
    assert master.scaling[2].counts_per_turn == 2**20
    master.send_torques([0.0, 0.0, 0.0])
    q, _qd = master.sync()
    assert q[1] == pytest.approx(emu.sensors.q_meas[1], abs=1e-12)


def test_cycles_in_lockstep_move_the_gimbal_as_the_model_says() -> None:
    master, emu, _ = _lockstep("fb-cycle", EmulatorConfig(q0=(0.1, 0.4, -0.2)))
    for node in emu.nodes.values():  # the holding brake off (0 N m): the walk's SYNCs run free
        node.v[node.S_BRAKE_T] = 0
    master.start()
    ref = Plant(q0=(0.1, 0.4, -0.2))
    for _ in range(emu.plant.k):  # the start-up cycles ran with zero torque
        ref.step((0.0, 0.0, 0.0))
    assert ref.state == emu.plant.state
    tau = (0.5, -0.3, 0.01)
    # what the drives apply: per mille of 8.3 N m, rounded, then back to N m
    applied = [round(t * 1e6 / 8300) * 8300 / 1e6 for t in tau]
    master.send_torques(tau)
    for _ in range(400):
        q, qd = master.sync()
        ref.step(applied)
        master.send_torques(tau)
        assert all(master.fresh)
    assert emu.plant.state == ref.state
    assert q == pytest.approx(list(emu.sensors.q_meas), abs=1e-12)
    assert master.missed == 0


def test_fault_is_reported_and_the_walk_recovers() -> None:
    master, emu, _ = _lockstep("fb-fault")
    master.start()
    master.sdo_write(2, 0x2000, 1, 0x8400)
    for _ in range(12):  # TPDO2 (statusword) goes on change, at most every 10 ms
        master.send_torques([0.0] * 3)
        master.sync()
    assert [(f.node, f.code) for f in master.faults] == [(2, 0x8400)]
    # link 2 hangs under gravity: the fault reaction's PI velocity loop stops it (at most
    # 0x2020:5 = 500 ms), then the holding brake takes it
    assert master.state(2) in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    for _ in range(600):
        master.send_torques([0.0] * 3)
        master.sync()
    assert master.state(2) is State.FAULT
    assert master.state(1) is State.OPERATION_ENABLED
    cause = master.health()
    assert cause is not None and (cause.kind, cause.node, cause.code) == (CauseKind.EMCY, 2,
                                                                          0x8400)
    assert str(cause) == "node 2: EMCY 0x8400 (over-speed), error register 0x21"
    assert not master.enabled
    master.enable()  # non-blocking: fault reset and the walk, carried by the next cycles
    cycles = 0
    while not master.enabled and cycles < 100:
        master.send_torques([0.0] * 3)
        master.sync()
        cycles += 1
    assert master.enabled and cycles > 1
    assert emu.nodes[2].state is State.OPERATION_ENABLED
    assert master.health() is None
    assert master.faults[-1].code == 0  # the drive's error-reset EMCY


def test_errors_name_the_node() -> None:
    master, _emu, _ = _lockstep("fb-err", EmulatorConfig(nodes=(1, 2)))
    with pytest.raises(MasterError, match=r"node 3, boot, 0x703 boot-up: none"):
        master.start()
    master2, _e2, _ = _lockstep("fb-err2")
    with pytest.raises(MasterError, match=r"node 1, write, 0x6060:00 Modes of operation: "
                       r"SDO abort 0x06090030 \(invalid value for parameter\)"):
        master2.sdo_write(1, 0x6060, 0, 3)


def test_real_time_against_a_serving_emulator() -> None:
    period = 0.005
    emu = DriveEmulator(can.Bus(interface="virtual", channel="fb-rt"),
                        EmulatorConfig(period=period, sensors=SensorConfig(dt=period)))
    stop = threading.Event()
    thread = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    thread.start()
    master = Cia402Master(MasterConfig(bus=BusConfig("virtual", "fb-rt"), cycle=period,
                                       timeout=1.0, tpdo_timeout=1.0), report=None)
    try:
        master.start()
        for _ in range(50):
            master.sync()
            master.send_torques((0.2, 0.2, 0.02))
        assert master.missed == 0
        assert all(emu.nodes[n].state is State.OPERATION_ENABLED for n in (1, 2, 3))
        master.shutdown()
        assert all(emu.nodes[n].state is State.SWITCH_ON_DISABLED for n in (1, 2, 3))
    finally:
        stop.set()
        thread.join()
        master.close()
        emu.bus.shutdown()


def test_the_bus_echo_of_its_own_frames_is_booked_between_cycles_and_not_logged_twice() -> None:
    """On a bus that hands a sender its own frames (udp_multicast does; here a virtual bus
    with receive_own_messages), the master's frame tap logs each frame once, as sent, and
    ``book_pending`` reads the echoes between cycles (the next SYNC goes out at once)."""
    emu = DriveEmulator(virtual_bus("fb-echo"))
    bus = can.Bus(interface="virtual", channel="fb-echo", receive_own_messages=True)
    try:
        def pump() -> None:
            emu.poll()
            emu.lockstep_tick()
        master = Cia402Master(None, bus=bus, pump=pump, report=lambda s: None)
        master.start()
        taps: list[tuple[int, bool]] = []
        master.frame_tap = lambda t, cob, data, rx: taps.append((cob, rx))
        for _ in range(20):
            master.sync()
            master.send_torques([0.0, 0.0, 0.0])
            master.book_pending()
            assert bus.recv(0.0) is None  # the echoes of this cycle's frames: read
        sent = {cob for cob, rx in taps if not rx}
        assert {0x080, 0x201, 0x202, 0x203} <= sent
        assert not [cob for cob, rx in taps if rx and cob in sent], taps[:12]
        assert sum(1 for cob, rx in taps if rx and 0x181 <= cob <= 0x183) == 60  # TPDO1s
    finally:
        bus.shutdown()
