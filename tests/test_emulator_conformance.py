"""Conformance, driven by a client nobody here wrote: python-canopen's RemoteNode / BaseNode402.

The emulator runs as it would as a process (``serve``, its own thread, real time); the
library configures each node by SDO, maps its PDOs from the EDS, sets CST, walks it to
OPERATION ENABLED and back, faults it, resets it, and receives its TPDOs on SYNC.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.sensors import SensorConfig
from protocol.eds import EDS_PATH

PERIOD = 0.01  # 100 Hz SYNC: real time on a loaded 2-core machine, with margin


@pytest.fixture()
def network() -> Iterator[tuple[canopen.Network, DriveEmulator]]:
    ch = "conformance"
    net = canopen.Network()
    net.connect(interface="virtual", channel=ch)
    emu = DriveEmulator(can.Bus(interface="virtual", channel=ch),
                        EmulatorConfig(period=PERIOD, sensors=SensorConfig(dt=PERIOD)))
    stop = threading.Event()
    thread = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield net, emu
    finally:
        net.sync.stop()
        stop.set()
        thread.join()
        net.disconnect()
        emu.bus.shutdown()


def _wait(cond: object, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.005)
    return False


def test_basenode402_configures_enables_faults_and_resets(
        network: tuple[canopen.Network, DriveEmulator]) -> None:
    net, emu = network
    nodes = []
    for node_id in (1, 2, 3):
        node = BaseNode402(node_id, str(EDS_PATH))
        net.add_node(node)
        nodes.append(node)
    for node in nodes:
        assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][4].raw == node.id
        node.sdo[0x1006].raw = round(PERIOD * 1e6)
        node.sdo[0x6072].raw = 800
        node.sdo[0x605A].raw = 2
        node.pdo.read(from_od=True)  # the master maps from its EDS ...
        node.pdo.save()  # ... by SDO, in pre-operational
        node.setup_402_state_machine(read_pdos=True)  # and reads it back
        assert [v.index for v in node.tpdo[1]] == [0x6064, 0x2052, 0x2051]
        assert [v.index for v in node.rpdo[1]] == [0x6040, 0x6071]
        node.rpdo[1]["Controlword"].raw = 0
        node.rpdo[1]["Target torque"].raw = 0
    received: dict[int, list[int]] = {1: [], 2: [], 3: []}
    for node in nodes:
        node.tpdo[1].add_callback(
            lambda m, n=node.id: received[n].append(m["Position actual value"].raw))
        node.nmt.state = "OPERATIONAL"
        node.rpdo[1].start(PERIOD)
    net.sync.start(PERIOD)
    assert _wait(lambda: all(len(v) > 5 for v in received.values()))  # TPDO1 on every SYNC
    for node in nodes:
        assert node.is_op_mode_supported("CYCLIC SYNCHRONOUS TORQUE")
        assert not node.is_op_mode_supported("PROFILED POSITION")
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
    # torque by RPDO moves the gimbal; positions come back by TPDO
    start = {n: v[-1] for n, v in received.items()}
    for node in nodes:
        node.rpdo[1]["Target torque"].raw = 60
    assert _wait(lambda: all(abs(received[n][-1] - start[n]) > 500 for n in (1, 2, 3)))
    for node in nodes:
        node.rpdo[1]["Target torque"].raw = 0
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
        node.state = "OPERATION ENABLED"
    # a drive fault: EMCY with its code and error register, FAULT, then the library's reset
    victim = nodes[1]
    victim.sdo[0x2000][1].raw = 0x4310
    assert _wait(lambda: any(e.code == 0x4310 for e in victim.emcy.active))
    emcy = [e for e in victim.emcy.active if e.code == 0x4310][0]
    assert emcy.register == 0x09
    assert _wait(lambda: victim.state == "FAULT")
    assert victim.sdo[0x603F].raw == 0x4310
    # the others go on (seen once in a full run on a loaded VM: node 1 in FAULT; its code
    # says which, next time)
    assert nodes[0].state == "OPERATION ENABLED", \
        f"node 1 {nodes[0].state}, error code 0x{nodes[0].sdo[0x603F].raw:04X}"
    victim.reset_from_fault()
    assert victim.state == "OPERATION ENABLED"
    assert _wait(lambda: victim.emcy.active == [])  # the error-reset EMCY cleared it
    assert emu.internal_errors == 0
    assert emu.nodes[2].transitions[-6:] == [13, 14, 15, 2, 3, 4]
