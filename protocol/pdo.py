"""PDO layouts and their fast codecs, read from the EDS so both ends share one definition.

Owns: the 32-bit mapping entry (index, sub-index, bit length), a PDO's communication and
mapping parameters as a frozen :class:`PdoLayout`, the default set of the EDS (docs/design.md ids:
RPDO1 controlword + target torque, TPDO1 position + velocity actual on every SYNC, TPDO2
statusword + torque actual on change with an event timer), and the precompiled ``struct``
codec of a mapping. Byte-aligned mappings of whole objects only (no bit fields, no dummy
entries): that is all this drive accepts, and it keeps every codec a single ``struct`` call.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from protocol.cia301 import COB_INVALID, SYNC_TYPES_MAX
from protocol.eds import Dictionary

__all__ = [
    "MappedObject", "PdoLayout", "compile_codec", "layout_from_dictionary", "default_layouts",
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


def compile_codec(objects: tuple[MappedObject, ...], dictionary: Dictionary) -> struct.Struct:
    """The little-endian ``struct`` that packs and unpacks a mapping in one call.

    Raises ValueError naming the entry if an object is absent, not mappable, not whole-sized,
    or the mapping exceeds 64 bits.
    """
    fmt = "<"
    total = 0
    for obj in objects:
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
    if total > MAX_PDO_BITS:
        raise ValueError(f"mapping is {total} bits, a PDO holds {MAX_PDO_BITS}")
    return struct.Struct(fmt)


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
