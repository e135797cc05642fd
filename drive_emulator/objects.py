"""The runtime object dictionary of one emulated drive: values, SDO access, write hooks.

Owns the values of every object of the EDS for one node, in a flat list indexed by slot
numbers fixed at construction (the drive's hot path and the PDO codecs use slots, never a
dict lookup per frame), and the SDO-level access rules: existence, access type, length,
range, then the drive's own check (a hook), each failing with its CiA 301 abort code. Must not
know the bus or the SDO protocol's framing (``sdo.py``) or what the objects mean (``drive.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from protocol.cia301 import Abort
from protocol.datatypes import REAL32, Value
from protocol.eds import Dictionary, ObjectEntry

__all__ = ["SdoAbort", "ObjectStore", "WriteHook"]

# A hook sees (subindex, new value) before the value is stored and may raise SdoAbort; it may
# also store derived values itself. Keyed by index.
WriteHook = Callable[[int, Value], None]


class SdoAbort(Exception):
    """An SDO request fails with ``code`` (an ``Abort``)."""

    def __init__(self, code: int, why: str = "") -> None:
        super().__init__(f"SDO abort 0x{code:08X}{': ' + why if why else ''}")
        self.code = int(code)


class ObjectStore:
    """Values of one node's objects. ``v[slot]`` is the value; ``slot(index, sub)`` finds it."""

    def __init__(self, dictionary: Dictionary) -> None:
        self.dictionary = dictionary
        self._slots: dict[tuple[int, int], int] = {}
        self._entries: list[ObjectEntry] = []
        for key, entry in dictionary.items():
            self._slots[key] = len(self._entries)
            self._entries.append(entry)
        self.v: list[Value] = [e.default for e in self._entries]
        self._factory: dict[int, Value] = {}
        self.hooks: dict[int, WriteHook] = {}

    def slot(self, index: int, subindex: int = 0) -> int:
        try:
            return self._slots[(index, subindex)]
        except KeyError:
            raise KeyError(f"object 0x{index:04X}:{subindex:02X} is not in the dictionary"
                           ) from None

    def entry(self, slot: int) -> ObjectEntry:
        return self._entries[slot]

    def get(self, index: int, subindex: int = 0) -> Value:
        return self.v[self.slot(index, subindex)]

    def set_factory(self, index: int, subindex: int, value: Value) -> None:
        """Replace the EDS default of an object for this node (restored by every reset)."""
        s = self.slot(index, subindex)
        self._factory[s] = value
        self.v[s] = value

    def reset(self, lo: int = 0x0000, hi: int = 0xFFFF) -> None:
        """Defaults (factory values where set) for every object with lo <= index <= hi."""
        for s, e in enumerate(self._entries):
            if lo <= e.index <= hi:
                self.v[s] = self._factory.get(s, e.default)

    def find(self, index: int, subindex: int) -> int:
        """Slot of ``index:subindex`` or the abort an SDO access to it gets."""
        s = self._slots.get((index, subindex))
        if s is not None:
            return s
        if index in self.dictionary.objects:
            raise SdoAbort(Abort.NO_SUBINDEX)
        raise SdoAbort(Abort.NO_OBJECT)

    def size_of(self, index: int, subindex: int) -> int:
        """Byte size of a numeric object (0 for variable-length ones); aborts like ``find``."""
        return self._entries[self.find(index, subindex)].dtype.size

    def sdo_read(self, index: int, subindex: int) -> bytes:
        s = self.find(index, subindex)
        e = self._entries[s]
        if not e.readable:
            raise SdoAbort(Abort.WRITE_ONLY)
        return e.dtype.encode(self.v[s])

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        s = self.find(index, subindex)
        e = self._entries[s]
        if not e.writable:
            raise SdoAbort(Abort.READ_ONLY)
        dt = e.dtype
        if dt.numeric:
            if len(data) > dt.size:
                raise SdoAbort(Abort.LENGTH_HIGH)
            if len(data) < dt.size:
                raise SdoAbort(Abort.LENGTH_LOW)
        value = dt.decode(data)
        if dt.code == REAL32 and isinstance(value, float) and not math.isfinite(value):
            raise SdoAbort(Abort.VALUE_INVALID, "not a finite number")
        side = e.check_range(value)
        if side == "high":
            raise SdoAbort(Abort.VALUE_HIGH)
        if side == "low":
            raise SdoAbort(Abort.VALUE_LOW)
        hook = self.hooks.get(index)
        if hook is not None:
            hook(subindex, value)
        self.v[s] = value

    def snapshot(self) -> Mapping[tuple[int, int], Value]:
        """All values by (index, subindex): for tests and diagnostics, not the hot path."""
        return {e.key: self.v[s] for s, e in enumerate(self._entries)}
