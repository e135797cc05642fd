"""The master's start-up finds out what is wrong and says so, naming node, step and object, and
leaves every drive disabled: a missing node, two devices answering as one node id, a wrong device
type, an SDO abort. Real python-can virtual buses, real emulated drives (in lockstep through the
master's pump, and in real time against a serving emulator for the timeouts)."""

from __future__ import annotations

import threading

import pytest

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.fieldbus import Cia402Master, MasterConfig, MasterError
from protocol.bus import BusConfig
from protocol.cia301 import NmtState
from protocol.cia402 import State

from helpers.bus import virtual_bus

pytestmark = pytest.mark.usefixtures("close_virtual_buses")


def _rig(channel: str, *configs: EmulatorConfig, mcfg: MasterConfig | None = None
         ) -> tuple[Cia402Master, list[DriveEmulator]]:
    emus = [DriveEmulator(virtual_bus(channel), c) for c in configs]

    def pump() -> None:
        for e in emus:
            e.poll()
    return Cia402Master(mcfg, bus=virtual_bus(channel), pump=pump, report=None), emus


def _all_disabled(emus: list[DriveEmulator]) -> bool:
    return all(not node.sm.powered for e in emus for node in e.nodes.values())


def test_missing_node_is_named_and_nothing_is_enabled() -> None:
    master, emus = _rig("st-missing", EmulatorConfig(nodes=(1, 2)))
    with pytest.raises(MasterError) as exc:
        master.start()
    assert str(exc.value).startswith("node 3, boot, 0x703 boot-up: none")
    assert "missing: 3" in str(exc.value)
    assert _all_disabled(emus)
    assert all(n.nmt == NmtState.PRE_OPERATIONAL for n in emus[0].nodes.values())


def test_missing_node_in_real_time_times_out() -> None:
    emu = DriveEmulator(virtual_bus("st-missing-rt"), EmulatorConfig(nodes=(1, 3)))
    stop = threading.Event()
    thread = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    thread.start()
    master = Cia402Master(MasterConfig(bus=BusConfig("virtual", "st-missing-rt"), timeout=0.2),
                          report=None)
    try:
        with pytest.raises(MasterError, match=r"^node 2, boot, 0x702 boot-up: none within "
                                              r"0.2 s after NMT reset communication"):
            master.start()
    finally:
        stop.set()
        thread.join()
        master.close()
    assert _all_disabled([emu])


def test_two_devices_with_one_node_id() -> None:
    # two emulators on one bus, both holding node 2
    master, emus = _rig("st-dup", EmulatorConfig(), EmulatorConfig(nodes=(2,)))
    with pytest.raises(MasterError) as exc:
        master.start()
    assert str(exc.value) == ("node 2, boot, boot-up: 2 boot-ups for one NMT reset "
                              "communication: two devices answer as node 2")
    assert _all_disabled(emus)


def test_a_drive_powering_up_during_the_reset_is_not_taken_for_two_devices() -> None:
    """A drive that sends its power-on boot-up as the master's reset goes out answers twice
    to that one reset (the drive emulator started beside the service did this); the master
    resets once more, sees one boot-up each, and starts."""
    import can

    master, emus = _rig("st-powerup", EmulatorConfig())
    bus = emus[0].bus
    first = [True]
    pump = master._pump
    assert pump is not None

    def late_power_on() -> None:
        if first[0]:  # node 1's power-on boot-up, crossing the first reset
            first[0] = False
            bus.send(can.Message(arbitration_id=0x701, data=b"\x00", is_extended_id=False))
        pump()
    master._pump = late_power_on
    master.start()
    assert not first[0]
    assert all(master.state(n) is State.OPERATION_ENABLED for n in (1, 2, 3))


def test_two_sdo_answers_to_one_request() -> None:
    # a second node 2 appears after the boot-ups (powered later): its SDO answers give it away
    channel = "st-dup-sdo"
    emus = [DriveEmulator(virtual_bus(channel))]
    late = DriveEmulator(virtual_bus(channel), EmulatorConfig(nodes=(2,)))
    booted = {"done": False}

    def pump() -> None:
        emus[0].poll()
        if booted["done"]:
            late.poll()
        else:
            while late.bus.recv(0.0) is not None:  # not on the bus yet: deaf to the NMT reset
                pass
            booted["done"] = True
            late.nodes[2].nmt = NmtState.PRE_OPERATIONAL
    master = Cia402Master(bus=virtual_bus(channel), pump=pump, report=None)
    with pytest.raises(MasterError) as exc:
        master.start()
    assert str(exc.value) == ("node 2, identify, 0x1000:00 Device type: 2 SDO answers to one "
                              "request: two devices answer as node 2")


def test_wrong_device_type_against_the_eds() -> None:
    master, emus = _rig("st-type", EmulatorConfig())
    # a drive of another profile: its own dictionary holds another 0x1000 (survives every reset)
    emus[0].nodes[3].store.set_factory(0x1000, 0, 0x00020191)
    with pytest.raises(MasterError) as exc:
        master.start()
    assert str(exc.value) == ("node 3, identify, 0x1000:00 Device type: the device says "
                              "0x00020191, the EDS 0x00020192: not the drive the EDS describes")
    assert _all_disabled(emus)


def test_sdo_abort_with_its_text() -> None:
    # a cycle the drives refuse (below their 250 us): the abort code and the standard's text
    master, emus = _rig("st-abort", EmulatorConfig(), mcfg=MasterConfig(cycle=1e-4))
    with pytest.raises(MasterError) as exc:
        master.start()
    assert str(exc.value) == ("node 1, configure, 0x1006:00 Communication cycle period: SDO "
                              "abort 0x06090032 (value of parameter written too low)")
    assert exc.value.abort == 0x06090032
    assert _all_disabled(emus)


def test_failure_during_the_walk_leaves_every_drive_disabled() -> None:
    # node 2 faults (over-temperature) whenever it reaches OPERATION ENABLED: the walk times out
    channel = "st-walk"
    emu = DriveEmulator(virtual_bus(channel))

    def pump() -> None:
        emu.poll()
        node = emu.nodes[2]
        if node.nmt == NmtState.OPERATIONAL and node.state is State.OPERATION_ENABLED:
            node.fault(0x4310)
    master = Cia402Master(MasterConfig(enable_timeout=0.2), bus=virtual_bus(channel), pump=pump,
                          report=None)
    with pytest.raises(MasterError) as exc:
        master.start()
    # at rest (the holding brake held it through the walk) the fault reaction ends at once
    assert str(exc.value).startswith("node 2, enable, 0x6041:00 Statusword: FAULT (0x")
    assert str(exc.value).endswith("not OPERATION ENABLED after 0.2 s")
    assert _all_disabled([emu])


def test_sdo_timeout_in_real_time_names_the_object() -> None:
    # node 1 boots but its SDO server never answers (a drive whose SDO channel is dead)
    emu = DriveEmulator(virtual_bus("st-sdo-rt"))
    emu.nodes[1].on_sdo = lambda data: None  # type: ignore[method-assign]
    stop = threading.Event()
    thread = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    thread.start()
    master = Cia402Master(MasterConfig(bus=BusConfig("virtual", "st-sdo-rt"), timeout=0.2,
                                       dup_window=0.0), report=None)
    try:
        with pytest.raises(MasterError, match=r"^node 1, identify, 0x1000:00 Device type: "
                                              r"no answer within 0.2 s$"):
            master.start()
    finally:
        stop.set()
        thread.join()
        master.close()
