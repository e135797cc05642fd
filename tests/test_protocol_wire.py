"""PDO layouts and codecs, unit scaling, bus-load arithmetic (checked against real bit stuffing)."""

from __future__ import annotations

import math
import random
import struct

import pytest

from protocol.bus import BusConfig, BusError, in_private_netns, open_bus
from protocol.busload import bus_load, frame_bits, pdo_frame_rates
from protocol.eds import load_dictionary
from protocol.pdo import MappedObject, compile_codec, default_layouts
from protocol.scaling import Scaling


def test_default_pdo_set_is_designs() -> None:
    lay = {p.name: p for p in default_layouts(load_dictionary(2))}
    r1, t1, t2 = lay["RPDO1"], lay["TPDO1"], lay["TPDO2"]
    assert (r1.cob_id, r1.valid, r1.transmission_type) == (0x202, True, 1)
    assert [(o.index, o.bits) for o in r1.objects] == [(0x6040, 16), (0x6071, 16)]
    assert (t1.cob_id, t1.transmission_type, t1.dlc) == (0x182, 1, 8)
    # position, velocity in 24 bits (0x606C's units) and the SYNC counter of the sample
    assert [(o.index, o.bits) for o in t1.objects] == [(0x6064, 32), (0x2052, 24), (0x2051, 8)]
    assert (t2.cob_id, t2.transmission_type) == (0x282, 255)
    assert [o.index for o in t2.objects] == [0x6041, 0x6077]
    assert t2.event_timer > 0 and t2.inhibit_time > 0
    assert not lay["RPDO2"].valid and lay["RPDO2"].cob_id == 0x302


def test_codec_round_trip_and_refusals() -> None:
    d = load_dictionary(1)
    st = compile_codec((MappedObject(0x6041, 0, 16), MappedObject(0x6064, 0, 32),
                        MappedObject(0x6077, 0, 16)), d)
    assert st.size == 8
    assert st.unpack(st.pack(0x1237, -123456, -1000)) == (0x1237, -123456, -1000)
    with pytest.raises(ValueError, match="not mappable"):
        compile_codec((MappedObject(0x1000, 0, 32),), d)
    with pytest.raises(ValueError, match="does not exist"):
        compile_codec((MappedObject(0x5555, 0, 8),), d)
    with pytest.raises(ValueError, match="mapped as 8"):
        compile_codec((MappedObject(0x6041, 0, 8),), d)
    with pytest.raises(ValueError, match="PDO holds 64"):
        compile_codec((MappedObject(0x6064, 0, 32),) * 3, d)
    assert MappedObject.from_value(0x60710010) == MappedObject(0x6071, 0, 16)


def test_a_24_bit_integer_packs_as_cia_301_says() -> None:
    """INTEGER24 (CiA 301 7.1.4.5): three bytes, little-endian, two's complement; the bytes
    here written out by hand."""
    d = load_dictionary(1)
    st = compile_codec((MappedObject(0x6064, 0, 32), MappedObject(0x2052, 0, 24),
                        MappedObject(0x2051, 0, 8)), d)
    assert st.size == 8
    wire = bytes.fromhex("78563412" "feffff" "f0")  # 0x12345678, -2, 240
    assert st.pack(0x12345678, -2, 240) == wire
    assert st.unpack(wire) == (0x12345678, -2, 240)
    buf = bytearray(8)
    st.pack_into(buf, 0, -1, 0x7FFFFF, 1)
    assert bytes(buf) == bytes.fromhex("ffffffff" "ffff7f" "01")
    assert st.unpack_from(bytes.fromhex("00000000" "000080" "00")) == (0, -0x800000, 0)
    with pytest.raises(struct.error, match="24 bits"):
        st.pack(0, 1 << 23, 0)


def test_scaling_from_the_dictionary() -> None:
    s = Scaling.from_objects(8300, (2**18, 50), (8000, 1), (50, 1))
    assert s.counts_per_turn == 2**18
    assert s.velocity_units_per_turn_s == 400_000
    assert s.position_from_si(math.pi) == 2**17
    assert s.position_to_si(2**17) == pytest.approx(math.pi, abs=1e-15)
    assert s.velocity_from_si(2 * math.pi) == 400_000
    assert s.torque_to_si(1000) == 8.3 and s.torque_to_si(-1) == -0.0083
    for permille in range(-1000, 1001):
        assert s.torque_from_si(s.torque_to_si(permille)) == permille
    assert s.torque_from_si(1e9) == 32767 and s.torque_from_si(-1e9) == -32768
    assert s.position_from_si(float("nan")) == 0
    with pytest.raises(ValueError, match="gear_shaft_revs"):
        Scaling.from_objects(8300, (2**18, 50), (8000, 1), (50, 0))


def _crc15(bits: list[int]) -> list[int]:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return [(crc >> (14 - i)) & 1 for i in range(15)]


def _frame_on_wire(can_id: int, data: bytes) -> int:
    """Bits of a real classic base frame (stuffed), built bit by bit, interframe space included."""
    head = [0] + [(can_id >> (10 - i)) & 1 for i in range(11)] + [0, 0, 0]  # SOF id RTR IDE r0
    head += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        head += [(byte >> (7 - i)) & 1 for i in range(8)]
    head += _crc15(head)
    stuffed, run, last = 0, 0, None
    for b in head:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:  # a stuff bit of the other level, which starts a new run
            stuffed += 1
            last, run = 1 - b, 1
    return len(head) + stuffed + 1 + 2 + 7 + 3  # CRC delimiter, ACK, EOF, IFS


def test_frame_bits_agree_with_stuffing_real_frames() -> None:
    rng = random.Random(7)
    for dlc in range(9):
        assert frame_bits(dlc) == 47 + 8 * dlc
        worst = frame_bits(dlc, worst_case=True)
        seen = 0
        payloads = [bytes(dlc), b"\xff" * dlc, bytes([0x0F, 0xF0] * 4)[:dlc],
                    bytes([0x78, 0x3C, 0x1E, 0x0F, 0x87, 0xC3, 0xE1, 0xF0])[:dlc]]
        payloads += [rng.randbytes(dlc) for _ in range(300)]
        for can_id in (0x000, 0x080, 0x181, 0x203, 0x7FF, 0x3C3):
            for p in payloads:
                n = _frame_on_wire(can_id, p)
                assert frame_bits(dlc) <= n <= worst, (dlc, hex(can_id), p.hex())
                seen = max(seen, n)
        assert seen > frame_bits(dlc)  # stuffing does happen


def test_default_set_at_1khz_is_62_5_nominal_75_5_worst() -> None:
    layouts = default_layouts(load_dictionary(1))
    load = bus_load(pdo_frame_rates(layouts, nodes=3, cycle_s=1e-3, heartbeat_ms=100), 1_000_000)
    # SYNC with its counter (1 B) 55 + 3 RPDO1 (4 B) 79 + 3 TPDO1 (8 B) 111 = 625 bit per ms
    assert load.cyclic_nominal == pytest.approx(0.625)
    # worst case: 65 + 3 * 95 + 3 * 135 = 755 bit per ms
    assert load.cyclic_worst == pytest.approx(0.755)
    # TPDO2 at most every inhibit time (10 ms) on three nodes, heartbeats at 10 Hz
    assert load.worst == pytest.approx(0.755 + 3 * 95 / 10_000 + 3 * 65 / 100_000)
    assert load.nominal < load.worst < 1.0


def test_bus_config_is_validated() -> None:
    with pytest.raises(BusError, match="not one of"):
        BusConfig(interface="kvaser")
    with pytest.raises(BusError, match="bitrate"):
        BusConfig(bitrate=5)
    bus = open_bus(BusConfig("virtual", "wire-test"))
    bus.shutdown()


@pytest.mark.skipif(in_private_netns(), reason="this check needs the host namespace")
def test_udp_multicast_is_refused_outside_a_private_namespace() -> None:
    with pytest.raises(BusError, match="private network namespace"):
        open_bus(BusConfig("udp_multicast"))
