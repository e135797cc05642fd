"""One SYNC period for three drives on the virtual bus (issue [E]): RPDO decode, physics step,
TPDO encode and send. Budget: median <= 150 us (the issue's budget at 1 kHz), timed as
tests/bench/budget.py says: the master's frames are sent before the clock is read, only
``emu.poll()`` is timed, median over 3000 periods, load-scaled."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest
from budget import Load, check, clock_overhead_ns, median

from drive_emulator.emulator import DriveEmulator

SYNC_US = 150.0


@pytest.fixture()
def rig() -> Iterator[tuple[can.BusABC, DriveEmulator]]:
    master = can.Bus(interface="virtual", channel="bench-emulator")
    emu = DriveEmulator(can.Bus(interface="virtual", channel="bench-emulator"))

    def send(cob: int, data: bytes) -> None:
        master.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    send(0x000, b"\x01\x00")
    for n in (1, 2, 3):
        send(0x600 + n, bytes((0x2F, 0x60, 0x60, 0, 10, 0, 0, 0)))
    for cw in (0x06, 0x07, 0x0F):
        for n in (1, 2, 3):
            send(0x200 + n, bytes((cw, 0, 40, 0)))
        send(0x080, b"")
    emu.poll()
    while master.recv(0.0) is not None:
        pass
    assert all(node.state.name == "OPERATION_ENABLED" for node in emu.nodes.values())
    yield master, emu
    master.shutdown()
    emu.bus.shutdown()


def test_sync_period_three_drives(rig: tuple[can.BusABC, DriveEmulator]) -> None:
    master, emu = rig
    rpdos = [can.Message(arbitration_id=0x200 + n, data=bytes((0x0F, 0, 40 * n, 0)),
                         is_extended_id=False) for n in (1, 2, 3)]
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    pc, poll, recv, send = time.perf_counter_ns, emu.poll, master.recv, master.send
    load = Load()
    raw: list[int] = []
    for i in range(3100):
        if i % 300 == 0:
            load.sample()
        while recv(0.0) is not None:  # the master reads the previous TPDOs
            pass
        for m in rpdos:
            send(m)
        send(sync)
        t0 = pc()
        poll()
        t1 = pc()
        if i >= 100:  # warm-up
            raw.append(t1 - t0)
    empty = clock_overhead_ns()
    assert emu.internal_errors == 0 and emu.k > 3000
    check("emulator_sync_period_3_drives", "median", median([(x - empty) / 1e3 for x in raw]),
          SYNC_US, load)
