"""One master per bus (gimbal_rt.fieldbus.master ``_no_other_master``): before its NMT reset
the master listens for frames only a master sends and refuses to start, naming what it heard,
before it has sent anything; with the bus quiet it starts as before.

Real parts: python-can virtual buses, the emulated drives, a second sender playing the other
master (its SYNCs and RPDOs, from a thread at 1 kHz). The end-to-end case (a second
``gimbal-rt run`` on udp_multicast beside a running service: exit 2, the first untouched) is
in tests/test_controlled_stop.py, whose service it reuses.
"""

from __future__ import annotations

import threading
import time

import can
import pytest

from drive_emulator.emulator import DriveEmulator
from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig, MasterError
from protocol.bus import BusConfig

from helpers.bus import virtual_bus


def _other_master(channel: str, stop: threading.Event, frames: list[can.Message]) -> None:
    bus = virtual_bus(channel)
    while not stop.is_set():
        for m in frames:
            bus.send(m)
        time.sleep(1e-3)


def test_a_second_master_is_refused_naming_what_it_heard() -> None:
    channel = "om-sync"
    emu = DriveEmulator(virtual_bus(channel))
    spy = virtual_bus(channel)  # everything on the bus, the master's frames included
    stop = threading.Event()
    other = [can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
             can.Message(arbitration_id=0x202, data=b"\x0f\x00\x00\x00", is_extended_id=False)]
    t = threading.Thread(target=_other_master, args=(channel, stop, other), daemon=True)
    t.start()
    try:
        time.sleep(0.02)
        master = Cia402Master(MasterConfig(bus=BusConfig("virtual", channel), timeout=0.5),
                              report=None)
        with pytest.raises(MasterError) as exc:
            master.start(enable=False)
        master.close()
    finally:
        stop.set()
        t.join()
    msg = str(exc.value)
    assert msg.startswith("another master on the bus: SYNC seen (0x080, "), msg
    assert "RPDO to node 2 seen (0x202, " in msg and " in 50 ms)" in msg, msg
    # 1 kHz for 50 ms: some tens of SYNCs (a loaded host sends fewer); at least 3
    n = int(msg.split("SYNC seen (0x080, ")[1].split(" ")[0])
    assert 3 <= n <= 100, msg
    # the master sent nothing: no NMT reset went out, no drive was touched
    ids = set()
    while (m := spy.recv(0.0)) is not None:
        ids.add(m.arbitration_id)
    assert 0x000 not in ids and not any(0x601 <= i <= 0x603 for i in ids), sorted(ids)
    emu.poll()
    assert all(n.nmt.name == "PRE_OPERATIONAL" for n in emu.nodes.values())


def test_a_quiet_bus_starts_as_before() -> None:
    channel = "om-quiet"
    emu = DriveEmulator(virtual_bus(channel))
    master = Cia402Master(bus=virtual_bus(channel), pump=emu.poll, report=None)
    master.start()
    assert master.enabled
