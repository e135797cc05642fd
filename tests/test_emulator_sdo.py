"""SDO server: expedited and segmented transfers, and every abort code the drive uses."""

from __future__ import annotations

import struct

import pytest
from test_emulator_support import Rig, SdoError

from protocol.cia301 import Abort


def req(cs: int, index: int, sub: int, data: bytes = b"") -> bytes:
    return bytes((cs,)) + struct.pack("<HB", index, sub) + data.ljust(4, b"\0")


def abort_of(r: bytes | None) -> int:
    assert r is not None and r[0] == 0x80, r
    return int(struct.unpack_from("<I", r, 4)[0])


def test_expedited_read_and_write() -> None:
    with Rig() as rig:
        assert rig.read(2, 0x1000, 0, "u32") == 0x00020192
        assert rig.read(2, 0x1018, 4, "u32") == 2
        assert rig.read(3, 0x6076, 0, "u32") == 8300
        rig.write(2, 0x6072, 0, 500, "u16")
        assert rig.read(2, 0x6072, 0, "u16") == 500
        assert rig.read(1, 0x6072, 0, "u16") == 1000  # other nodes untouched
        rig.write(1, 0x2010, 1, 2.5, "f32")
        assert rig.read(1, 0x2010, 1, "f32") == 2.5
        # expedited without size indicated: the object's own length is used
        r = rig.sdo_raw(1, req(0x22, 0x6072, 0, struct.pack("<H", 321)))
        assert r is not None and r[0] == 0x60
        assert rig.read(1, 0x6072, 0, "u16") == 321


def _segmented_upload(rig: Rig, node: int, index: int, sub: int) -> bytes:
    r = rig.sdo_raw(node, req(0x40, index, sub))
    assert r is not None and r[0] == 0x41
    size = struct.unpack_from("<I", r, 4)[0]
    out = b""
    toggle = 0
    while True:
        r = rig.sdo_raw(node, bytes((0x60 | toggle,)) + bytes(7))
        assert r is not None and r[0] & 0xE0 == 0x00 and r[0] & 0x10 == toggle
        n = 7 - ((r[0] >> 1) & 7)
        out += r[1:1 + n]
        toggle ^= 0x10
        if r[0] & 1:
            break
    assert len(out) == size
    return out


def test_segmented_upload_of_a_string() -> None:
    with Rig() as rig:
        assert _segmented_upload(rig, 1, 0x1008, 0) == b"gimbal_rt emulated CiA-402 servodrive"


def test_segmented_download() -> None:
    with Rig() as rig:
        r = rig.sdo_raw(1, req(0x21, 0x1017, 0, struct.pack("<I", 2)))
        assert r is not None and r[0] == 0x60
        r = rig.sdo_raw(1, bytes((0x00 | (5 << 1) | 1,)) + struct.pack("<H", 250) + bytes(5))
        assert r is not None and r[0] == 0x20
        assert rig.read(1, 0x1017, 0, "u16") == 250


def test_python_canopen_client_expedited_and_segmented() -> None:
    # the third-party client against the emulator, driven in lockstep by a thread-free pump
    import threading

    import canopen

    from protocol.eds import EDS_PATH

    with Rig() as rig:
        net = canopen.Network(rig.master)
        net.connect()
        node = net.add_node(1, str(EDS_PATH))
        stop = threading.Event()
        pump = threading.Thread(target=rig.emu.serve, args=(stop,), daemon=True)
        pump.start()
        try:
            assert node.sdo[0x1008].raw == "gimbal_rt emulated CiA-402 servodrive"
            node.sdo.download(0x6072, 0, struct.pack("<H", 777), force_segment=True)
            assert node.sdo[0x6072].raw == 777
            with pytest.raises(canopen.SdoAbortedError) as exc:
                node.sdo[0x6041].raw = 1
            assert exc.value.code == Abort.READ_ONLY
        finally:
            stop.set()
            pump.join()
            net.disconnect()


ABORT_CASES = [
    ("unknown object", req(0x40, 0x5000, 0), Abort.NO_OBJECT),
    ("unknown sub-index", req(0x40, 0x1018, 9), Abort.NO_SUBINDEX),
    ("write read-only", req(0x2B, 0x6041, 0, b"\x01\x00"), Abort.READ_ONLY),
    ("write const", req(0x2F, 0x1018, 0, b"\x05"), Abort.READ_ONLY),
    ("read write-only", req(0x40, 0x2000, 1), Abort.WRITE_ONLY),
    ("too long", req(0x23, 0x6040, 0, b"\x06\x00\x00\x00"), Abort.LENGTH_HIGH),
    ("too short", req(0x2F, 0x6072, 0, b"\x06"), Abort.LENGTH_LOW),
    ("too high", req(0x2B, 0x6072, 0, struct.pack("<H", 1001)), Abort.VALUE_HIGH),
    ("too low", req(0x2B, 0x605A, 0, struct.pack("<h", -1)), Abort.VALUE_LOW),
    ("REAL32 above limit", req(0x23, 0x2001, 1, struct.pack("<f", 25.0)), Abort.VALUE_HIGH),
    ("REAL32 NaN", req(0x23, 0x2010, 1, struct.pack("<f", float("nan"))), Abort.VALUE_INVALID),
    ("mode not supported", req(0x2F, 0x6060, 0, b"\x03"), Abort.VALUE_INVALID),
    ("cycle period", req(0x23, 0x1006, 0, struct.pack("<I", 100_001)), Abort.VALUE_HIGH),
    ("fault code", req(0x2B, 0x2000, 1, struct.pack("<H", 0x1234)), Abort.VALUE_INVALID),
    ("transmission type", req(0x2F, 0x1800, 2, b"\xfc"), Abort.VALUE_INVALID),
    ("COB-ID while valid", req(0x23, 0x1800, 1, struct.pack("<I", 0x190)), Abort.VALUE_INVALID),
    ("extended COB-ID", req(0x23, 0x1800, 1, struct.pack("<I", 0xA0000181)), Abort.VALUE_INVALID),
    ("mapping while valid", req(0x2F, 0x1A00, 0, b"\x00"), Abort.STORE_STATE),
    ("command specifier", bytes((0xE0,)) + bytes(7), Abort.COMMAND),
    ("block download", req(0xC6, 0x1008, 0), Abort.COMMAND),
    ("block upload", req(0xA4, 0x1008, 0), Abort.COMMAND),
    ("segment without transfer", bytes((0x60,)) + bytes(7), Abort.COMMAND),
    ("segmented size mismatch", req(0x21, 0x6040, 0, struct.pack("<I", 4)), Abort.LENGTH_HIGH),
]


@pytest.mark.parametrize("name, frame, code", ABORT_CASES, ids=[c[0] for c in ABORT_CASES])
def test_abort_codes(name: str, frame: bytes, code: int) -> None:
    with Rig() as rig:
        before = rig.emu.nodes[1].store.snapshot()
        r = rig.sdo_raw(1, frame)
        assert abort_of(r) == code
        if frame[0] & 0xE0 in (0x20, 0x40):  # the abort names the object of the request
            assert r is not None and r[1:4] == frame[1:4]
        assert rig.emu.nodes[1].store.snapshot() == before  # a refused write changes nothing


def test_mapping_aborts() -> None:
    with Rig() as rig:
        w = rig.write
        w(1, 0x1400, 1, 0x80000201, "u32")  # RPDO1 invalid: mapping may change now
        w(1, 0x1600, 0, 0, "u8")
        cases = [
            (0x1600, 1, 0x60410010, Abort.NOT_MAPPABLE),  # statusword is not writable
            (0x1600, 1, 0x10000020, Abort.NOT_MAPPABLE),  # device type is not mappable
            (0x1600, 1, 0x55550008, Abort.NO_OBJECT),
            (0x1600, 1, 0x60400008, Abort.INCOMPATIBLE),  # half a controlword
        ]
        for index, sub, value, code in cases:
            with pytest.raises(SdoError) as exc:
                w(1, index, sub, value, "u32")
            assert exc.value.code == code, hex(value)
        for i, entry in enumerate((0x607A0020, 0x607A0020, 0x60710010), start=1):
            w(1, 0x1600, i, entry, "u32")
        with pytest.raises(SdoError) as exc:
            w(1, 0x1600, 0, 3, "u8")  # 80 bits
        assert exc.value.code == Abort.PDO_LENGTH
        with pytest.raises(SdoError) as exc:
            w(1, 0x1600, 0, 9, "u8")
        assert exc.value.code == Abort.VALUE_HIGH
        w(1, 0x1600, 0, 2, "u8")
        with pytest.raises(SdoError) as exc:
            w(1, 0x1600, 1, 0x60400010, "u32")  # count is not 0
        assert exc.value.code == Abort.STORE_STATE
        rig.nmt(0x01)
        with pytest.raises(SdoError) as exc:
            w(1, 0x1600, 0, 0, "u8")  # operational
        assert exc.value.code == Abort.STORE_STATE


def test_segmented_toggle_and_length_errors() -> None:
    with Rig() as rig:
        r = rig.sdo_raw(1, req(0x40, 0x1008, 0))
        assert r is not None and r[0] == 0x41
        assert abort_of(rig.sdo_raw(1, bytes((0x70,)) + bytes(7))) == Abort.TOGGLE
        # download: indicated 2 bytes, sent 3
        rig.sdo_raw(1, req(0x21, 0x1017, 0, struct.pack("<I", 2)))
        r = rig.sdo_raw(1, bytes((0x00 | (4 << 1) | 1,)) + b"\x01\x02\x03" + bytes(4))
        assert abort_of(r) == Abort.LENGTH
        # download without indicated size, past the buffer
        rig.sdo_raw(1, req(0x20, 0x1017, 0))
        toggle, r = 0, None
        for _ in range(150):
            r = rig.sdo_raw(1, bytes((toggle,)) + bytes(7))
            toggle ^= 0x10
            if r is not None and r[0] == 0x80:
                break
        assert abort_of(r) == Abort.OUT_OF_MEMORY


def test_no_answer_when_stopped_or_malformed() -> None:
    with Rig() as rig:
        assert rig.sdo_raw(1, req(0x40, 0x1000, 0)[:7]) is None  # 7 bytes: not an SDO
        assert rig.sdo_raw(1, bytes((0x80,)) + bytes(7)) is None  # client abort: no answer
        rig.nmt(0x02, 1)
        assert rig.sdo_raw(1, req(0x40, 0x1000, 0)) is None
        assert rig.sdo_raw(2, req(0x40, 0x1000, 0)) is not None
        rig.send(0x604, req(0x40, 0x1000, 0))  # a node nobody emulates
        assert rig.pump() == []
