"""Whatever arrives on the bus, the emulator answers with an abort or nothing, never raises."""

from __future__ import annotations

import random
import struct

import can
from test_emulator_support import Rig, frames

from protocol.cia402 import State

# ids the drives listen to (NMT, SYNC, SDO, RPDO1/2, a heartbeat) get most of the garbage, so
# every handler sees plenty of it; the rest is spread over the whole 11-bit range.
HOT = [0x000, 0x080, 0x201, 0x202, 0x203, 0x301, 0x302, 0x601, 0x602, 0x603, 0x604, 0x77F]


def _garbage(rng: random.Random) -> can.Message:
    cob = rng.choice(HOT) if rng.random() < 0.6 else rng.randrange(0x800)
    data = rng.randbytes(rng.randrange(9))
    if cob in (0x601, 0x602, 0x603) and rng.random() < 0.7 and len(data) == 8:
        # a plausible SDO request to a random object: reaches the object checks
        cs = rng.choice((0x40, 0x2F, 0x2B, 0x23, 0x21, 0x00, 0x60, 0xA0, 0xC0, 0x80))
        index = rng.choice((0x1000, 0x1006, 0x1017, 0x1400, 0x1600, 0x1800, 0x1A00, 0x6040,
                            0x6060, 0x6072, 0x2000, 0x2001, 0x2010, 0x2020, rng.randrange(65536)))
        data = bytes((cs,)) + struct.pack("<HB", index, rng.randrange(10)) + data[4:]
    elif cob == 0x000 and rng.random() < 0.5:  # a well-formed NMT command, mostly "start"
        data = bytes((rng.choice((0x01, 0x01, 0x01, 0x02, 0x80, 0x81, 0x82)),
                      rng.choice((0, 1, 2, 3, 9))))
    elif cob in (0x201, 0x202, 0x203) and rng.random() < 0.6:  # a plausible RPDO1
        cw = rng.choice((0x06, 0x07, 0x0F, 0x0F, 0x0F, 0x80, 0x00, 0x02, rng.randrange(65536)))
        data = struct.pack("<Hh", cw, rng.randrange(-1500, 1500))
    elif cob == 0x080 and rng.random() < 0.5:
        data = b""
    flag = rng.random()
    return can.Message(arbitration_id=cob, data=data, is_extended_id=flag < 0.02,
                       is_remote_frame=0.02 <= flag < 0.04, is_error_frame=0.04 <= flag < 0.05)


def test_flood_of_100k_random_frames() -> None:
    rng = random.Random(2024)
    with Rig() as rig:
        emu = rig.emu
        for i in range(100_000):
            emu.process(_garbage(rng))
            if i % 2000 == 0:
                rig.drain()
                emu.tick(i * 1e-4)
        rig.drain()
        assert emu.internal_errors == 0
        assert emu.tx_errors == 0
        assert emu.frames_in == 100_000
        assert emu.k > 1000  # plenty of SYNCs got through and stepped the physics
        # and the drives still work afterwards
        boot = rig.nmt(0x81)
        assert sorted(frames(boot, 0x700 + n) == [b"\0"] for n in (1, 2, 3)) == [True] * 3
        assert rig.read(1, 0x1000, 0, "u32") == 0x00020192
        rig.enable_cst()
        for node in (1, 2, 3):
            assert rig.emu.nodes[node].state is State.OPERATION_ENABLED
        assert len(frames(rig.sync(), 0x181)) == 1
