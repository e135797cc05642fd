"""One SYNC period for three drives on the virtual bus: RPDO decode, physics step, TPDO encode
and send. Target: median <= 150 us (the issue's budget at 1 kHz)."""

from __future__ import annotations

import can
import pytest

from drive_emulator.emulator import DriveEmulator


@pytest.fixture()
def rig() -> object:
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


def test_sync_period_three_drives(benchmark: object, rig: tuple[can.BusABC, DriveEmulator]
                                  ) -> None:
    master, emu = rig
    rpdos = [can.Message(arbitration_id=0x200 + n, data=bytes((0x0F, 0, 40 * n, 0)),
                         is_extended_id=False) for n in (1, 2, 3)]
    sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)

    def setup() -> None:
        while master.recv(0.0) is not None:  # the master reads the previous TPDOs
            pass
        for m in rpdos:
            master.send(m)
        master.send(sync)

    benchmark.pedantic(emu.poll, setup=setup, rounds=3000, warmup_rounds=100)  # type: ignore[attr-defined]
    assert emu.internal_errors == 0 and emu.k > 3000
