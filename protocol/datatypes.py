"""CANopen basic data types (CiA 301 section 7.1) as the bus sees them.

Owns the mapping from a data-type code of the object dictionary to its wire form: size in
bytes, little-endian ``struct`` format, numeric range, and the (de)coding of one value. Knows
nothing about particular objects (see ``eds.py``) or PDOs (see ``pdo.py``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

__all__ = [
    "BOOLEAN", "INTEGER8", "INTEGER16", "INTEGER24", "INTEGER32", "UNSIGNED8", "UNSIGNED16",
    "UNSIGNED32",
    "REAL32", "VISIBLE_STRING", "OCTET_STRING", "DOMAIN", "REAL64", "INTEGER64", "UNSIGNED64",
    "DataType", "DATA_TYPES", "data_type", "Value",
]

BOOLEAN = 0x0001
INTEGER8 = 0x0002
INTEGER16 = 0x0003
INTEGER24 = 0x0010
INTEGER32 = 0x0004
UNSIGNED8 = 0x0005
UNSIGNED16 = 0x0006
UNSIGNED32 = 0x0007
REAL32 = 0x0008
VISIBLE_STRING = 0x0009
OCTET_STRING = 0x000A
DOMAIN = 0x000F
REAL64 = 0x0011
INTEGER64 = 0x0015
UNSIGNED64 = 0x001B

Value = int | float | bytes | str


@dataclass(frozen=True)
class DataType:
    """One basic type. ``size`` is 0 for the variable-length types (strings, domain)."""

    code: int
    name: str
    fmt: str  # struct format character, "" for variable-length types ("3s": 24 bits)
    size: int
    lo: float  # numeric range (inclusive); nan for non-numeric types
    hi: float

    @property
    def numeric(self) -> bool:
        return self.size > 0

    @property
    def is_float(self) -> bool:
        return self.fmt in ("f", "d")

    @property
    def bits(self) -> int:
        return 8 * self.size

    def encode(self, value: Value) -> bytes:
        """Wire bytes of ``value``; raises ValueError (naming the type) if it does not fit."""
        if not self.numeric:
            if isinstance(value, str):
                return value.encode("latin-1")
            if isinstance(value, bytes | bytearray):
                return bytes(value)
            raise ValueError(f"{self.name} needs bytes or str, got {type(value).__name__}")
        if isinstance(value, bytes | bytearray | str):
            raise ValueError(f"{self.name} needs a number, got {type(value).__name__}")
        if self.is_float:
            return struct.pack("<" + self.fmt, float(value))
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"{self.name} needs an integer, got {value!r}")
        iv = int(value)
        if not self.lo <= iv <= self.hi:
            raise ValueError(f"{iv} is outside the range of {self.name} "
                             f"[{self.lo:.0f}, {self.hi:.0f}]")
        if self.size == 3:  # struct has no 24-bit integer
            return iv.to_bytes(3, "little", signed=self.lo < 0)
        return struct.pack("<" + self.fmt, iv)

    def decode(self, data: bytes | bytearray) -> Value:
        """The value of exactly ``size`` wire bytes (any length for variable-length types)."""
        if not self.numeric:
            if self.code == VISIBLE_STRING:
                return bytes(data).decode("latin-1")
            return bytes(data)
        if len(data) != self.size:
            raise ValueError(f"{self.name} takes {self.size} bytes, got {len(data)}")
        if self.size == 3:
            return int.from_bytes(data, "little", signed=self.lo < 0)
        value: int | float = struct.unpack("<" + self.fmt, data)[0]
        return value


def _int(code: int, name: str, fmt: str, size: int, signed: bool) -> DataType:
    bits = 8 * size
    lo = -(1 << (bits - 1)) if signed else 0
    hi = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1
    return DataType(code, name, fmt, size, float(lo), float(hi))


DATA_TYPES: dict[int, DataType] = {
    t.code: t
    for t in (
        _int(BOOLEAN, "BOOLEAN", "B", 1, False),
        _int(INTEGER8, "INTEGER8", "b", 1, True),
        _int(INTEGER16, "INTEGER16", "h", 2, True),
        _int(INTEGER24, "INTEGER24", "3s", 3, True),
        _int(INTEGER32, "INTEGER32", "i", 4, True),
        _int(UNSIGNED8, "UNSIGNED8", "B", 1, False),
        _int(UNSIGNED16, "UNSIGNED16", "H", 2, False),
        _int(UNSIGNED32, "UNSIGNED32", "I", 4, False),
        _int(INTEGER64, "INTEGER64", "q", 8, True),
        _int(UNSIGNED64, "UNSIGNED64", "Q", 8, False),
        DataType(REAL32, "REAL32", "f", 4, -3.4028234663852886e38, 3.4028234663852886e38),
        DataType(REAL64, "REAL64", "d", 8, -math.inf, math.inf),
        DataType(VISIBLE_STRING, "VISIBLE_STRING", "", 0, math.nan, math.nan),
        DataType(OCTET_STRING, "OCTET_STRING", "", 0, math.nan, math.nan),
        DataType(DOMAIN, "DOMAIN", "", 0, math.nan, math.nan),
    )
}


def data_type(code: int) -> DataType:
    """The type of ``code``; ValueError naming the code if this project does not support it."""
    try:
        return DATA_TYPES[code]
    except KeyError:
        raise ValueError(f"unsupported CANopen data type 0x{code:04X}") from None
