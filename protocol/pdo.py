"""PDO layouts and their fast codecs, read from the EDS so both ends share one definition.

Owns: the 32-bit mapping entry (index, sub-index, bit length), a PDO's communication and
mapping parameters as a frozen :class:`PdoLayout`, the default set of the EDS (docs/design.md ids:
RPDO1 controlword + target torque, TPDO1 position + velocity actual (24 bit) + the counter of
the SYNC answered on every SYNC, TPDO2 statusword + torque actual on change with an event
timer), and the precompiled ``struct``
codec of a mapping. Byte-aligned mappings of whole objects only (no bit fields, no dummy
entries): that is all this drive accepts, and it keeps every codec a single ``struct`` call,
plus an int conversion per 24-bit object (struct has none; TPDO1's velocity is one).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from protocol.cia301 import COB_INVALID, SYNC_TYPES_MAX
from protocol.eds import Dictionary

__all__ = [
    "MappedObject", "PdoLayout", "Codec", "Codec24", "compile_codec", "layout_from_dictionary",
    "default_layouts",
    "RPDO_COMM", "RPDO_MAP", "TPDO_COMM", "TPDO_MAP", "MAX_PDO_BITS",
]

RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
MAX_PDO_BITS = 64


@dataclass(frozen=True)
class MappedObject:
    """One mapping entry: object ``index:subindex`` of ``bits`` length."""

    index: int
    subindex: int
    bits: int

    @classmethod
    def from_value(cls, value: int) -> MappedObject:
        return cls((value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF)

    @property
    def value(self) -> int:
        return (self.index << 16) | (self.subindex << 8) | self.bits


@dataclass(frozen=True)
class PdoLayout:
    """Communication + mapping parameters of one PDO, as a master configures it."""

    name: str  # "RPDO1", "TPDO2", ...
    receive: bool  # True: RPDO (master -> drive)
    cob_id: int  # 11-bit id, without the flag bits
    valid: bool
    transmission_type: int
    inhibit_time: int  # 100 us units (TPDO only; 0 = none)
    event_timer: int  # ms (TPDO: event timer; RPDO: deadline monitoring; 0 = off)
    objects: tuple[MappedObject, ...]

    @property
    def dlc(self) -> int:
        return sum(o.bits for o in self.objects) // 8

    @property
    def synchronous(self) -> bool:
        return self.transmission_type <= SYNC_TYPES_MAX

    @property
    def every_sync(self) -> int:
        """For synchronous cyclic types 1-240: the number of SYNCs per transmission (else 0)."""
        return self.transmission_type if 1 <= self.transmission_type <= SYNC_TYPES_MAX else 0


class Codec24:
    """A mapping with 24-bit integers: one ``struct`` (``3s`` for each of them) and the int
    conversions of those fields; the interface of ``struct.Struct`` that PDOs use."""

    __slots__ = ("_st", "_i24", "size", "format")

    def __init__(self, fmt: str, fields24: Sequence[tuple[int, bool]]) -> None:
        self._st = struct.Struct(fmt)
        self._i24 = tuple(fields24)  # (field index, signed)
        self.size = self._st.size
        self.format = fmt

    def unpack_from(self, buffer: bytes | bytearray | memoryview, offset: int = 0
                    ) -> tuple[Any, ...]:
        v = list(self._st.unpack_from(buffer, offset))
        for i, signed in self._i24:
            v[i] = int.from_bytes(v[i], "little", signed=signed)
        return tuple(v)

    def unpack(self, buffer: bytes | bytearray) -> tuple[Any, ...]:
        if len(buffer) != self.size:
            raise struct.error(f"unpack requires a buffer of {self.size} bytes")
        return self.unpack_from(buffer)

    def _wire(self, values: tuple[object, ...]) -> list[object]:
        v = list(values)
        for i, signed in self._i24:
            x = v[i]
            if not isinstance(x, int):
                raise struct.error(f"field {i}: a 24-bit integer needs an int, got {x!r}")
            try:
                v[i] = x.to_bytes(3, "little", signed=signed)
            except OverflowError:
                raise struct.error(f"field {i}: {x} does not fit in 24 bits") from None
        return v

    def pack(self, *values: object) -> bytes:
        return self._st.pack(*self._wire(values))

    def pack_into(self, buffer: bytearray | memoryview, offset: int, *values: object) -> None:
        self._st.pack_into(buffer, offset, *self._wire(values))


#: What :func:`compile_codec` returns: a plain ``struct`` unless a 24-bit object is mapped.
Codec = struct.Struct | Codec24


def compile_codec(objects: tuple[MappedObject, ...], dictionary: Dictionary) -> Codec:
    """The little-endian ``struct`` that packs and unpacks a mapping in one call (a
    :class:`Codec24` when a 24-bit integer is mapped).

    Raises ValueError naming the entry if an object is absent, not mappable, not whole-sized,
    or the mapping exceeds 64 bits.
    """
    fmt = "<"
    total = 0
    fields24: list[tuple[int, bool]] = []
    for n, obj in enumerate(objects):
        try:
            entry = dictionary.entry(obj.index, obj.subindex)
        except KeyError:
            raise ValueError(f"mapped object 0x{obj.index:04X}:{obj.subindex:02X} does not exist"
                             ) from None
        if not entry.pdo_mappable:
            raise ValueError(f"0x{obj.index:04X}:{obj.subindex:02X} ({entry.name}) is not mappable")
        if obj.bits != entry.dtype.bits:
            raise ValueError(f"0x{obj.index:04X}:{obj.subindex:02X} is {entry.dtype.bits} bits, "
                             f"mapped as {obj.bits}")
        fmt += entry.dtype.fmt
        total += obj.bits
        if entry.dtype.size == 3:
            fields24.append((n, entry.dtype.lo < 0))
    if total > MAX_PDO_BITS:
        raise ValueError(f"mapping is {total} bits, a PDO holds {MAX_PDO_BITS}")
    return Codec24(fmt, fields24) if fields24 else struct.Struct(fmt)


def layout_from_dictionary(dictionary: Dictionary, receive: bool, number: int) -> PdoLayout:
    """The default (EDS) layout of RPDO/TPDO ``number`` (1-based)."""
    comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
    mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1

    def val(index: int, sub: int, fallback: int = 0) -> int:
        if (index, sub) not in dictionary:
            return fallback
        v = dictionary.default(index, sub)
        if not isinstance(v, int):
            raise ValueError(f"0x{index:04X}:{sub:02X} is not an integer")
        return v

    cob = val(comm, 1)
    count = val(mapping, 0)
    objects = tuple(MappedObject.from_value(val(mapping, i)) for i in range(1, count + 1))
    layout = PdoLayout(
        name=f"{'RPDO' if receive else 'TPDO'}{number}", receive=receive, cob_id=cob & 0x7FF,
        valid=not cob & COB_INVALID, transmission_type=val(comm, 2),
        inhibit_time=val(comm, 3), event_timer=val(comm, 5), objects=objects,
    )
    compile_codec(objects, dictionary)  # the EDS must describe codable mappings
    return layout


def default_layouts(dictionary: Dictionary) -> tuple[PdoLayout, ...]:
    """Every PDO the EDS defines, RPDOs first, valid or not."""
    out = []
    for receive, base in ((True, RPDO_COMM), (False, TPDO_COMM)):
        n = 1
        while base + n - 1 in dictionary.objects:
            out.append(layout_from_dictionary(dictionary, receive, n))
            n += 1
    return tuple(out)
