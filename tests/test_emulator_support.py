"""Shared rig for the emulator tests (no tests here): a master bus and the emulator in lockstep.

Everything runs in one thread on a python-can ``virtual`` channel of its own: the test sends
frames on the master bus, :meth:`Rig.pump` lets the emulator handle them (``poll``) and returns
what came back. No sleeps, no clocks: the same calls give the same frames.
"""

from __future__ import annotations

import itertools
import struct

import can

from drive_emulator.emulator import DriveEmulator, EmulatorConfig

_channels = itertools.count()

FMT = {"u8": "<B", "u16": "<H", "u32": "<I", "i8": "<b", "i16": "<h", "i32": "<i", "f32": "<f"}


class SdoError(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"abort 0x{code:08X}")
        self.code = code


class Rig:
    def __init__(self, config: EmulatorConfig | None = None) -> None:
        ch = f"rig-{next(_channels)}-{id(self):x}"  # unique even if this module loads twice
        self.master = can.Bus(interface="virtual", channel=ch)
        self.emu = DriveEmulator(can.Bus(interface="virtual", channel=ch), config)
        self.log: list[can.Message] = []
        self.boot_frames = self.drain()

    def close(self) -> None:
        self.master.shutdown()
        self.emu.bus.shutdown()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # frames
    def send(self, cob: int, data: bytes | bytearray = b"") -> None:
        self.master.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def drain(self) -> list[can.Message]:
        out = []
        while (m := self.master.recv(0.0)) is not None:
            out.append(m)
        self.log += out
        return out

    def pump(self) -> list[can.Message]:
        self.emu.poll()
        return self.drain()

    # services
    def nmt(self, command: int, node: int = 0) -> list[can.Message]:
        self.send(0x000, bytes((command, node)))
        return self.pump()

    def sdo_raw(self, node: int, request: bytes) -> bytes | None:
        self.send(0x600 + node, request)
        replies = [m for m in self.pump() if m.arbitration_id == 0x580 + node]
        assert len(replies) <= 1
        return bytes(replies[0].data) if replies else None

    def write(self, node: int, index: int, sub: int, value: float, kind: str) -> None:
        data = struct.pack(FMT[kind], value)
        cs = 0x23 | (4 - len(data)) << 2
        r = self.sdo_raw(node, bytes((cs,)) + struct.pack("<HB", index, sub) + data.ljust(4, b"\0"))
        assert r is not None, "no SDO response"
        if r[0] == 0x80:
            raise SdoError(struct.unpack_from("<I", r, 4)[0])
        assert r[0] == 0x60 and r[1:4] == struct.pack("<HB", index, sub)

    def read(self, node: int, index: int, sub: int, kind: str) -> float:
        r = self.sdo_raw(node, bytes((0x40,)) + struct.pack("<HB", index, sub) + bytes(4))
        assert r is not None, "no SDO response"
        if r[0] == 0x80:
            raise SdoError(struct.unpack_from("<I", r, 4)[0])
        size = struct.calcsize(FMT[kind])
        assert r[0] == 0x43 | (4 - size) << 2, hex(r[0])
        value: float = struct.unpack_from(FMT[kind], r, 4)[0]
        return value

    def sync(self, n: int = 1) -> list[can.Message]:
        out = []
        for _ in range(n):
            self.send(0x080)
            out += self.pump()
        return out

    def rpdo1(self, node: int, controlword: int, torque: int = 0) -> None:
        self.send(0x200 + node, struct.pack("<Hh", controlword, torque))

    def enable_cst(self, nodes: tuple[int, ...] = (1, 2, 3), torque: int = 0) -> None:
        """Operational, mode 10, walked to OPERATION ENABLED by RPDO + SYNC."""
        self.nmt(0x01)
        for n in nodes:
            self.write(n, 0x6060, 0, 10, "i8")
        for cw in (0x06, 0x07, 0x0F):
            for n in nodes:
                self.rpdo1(n, cw, torque)
            self.sync()
        for n in nodes:
            assert self.emu.nodes[n].state.label == "OPERATION ENABLED"

    def statusword(self, node: int) -> int:
        return int(self.read(node, 0x6041, 0, "u16"))


def frames(msgs: list[can.Message], cob: int) -> list[bytes]:
    return [bytes(m.data) for m in msgs if m.arbitration_id == cob]
