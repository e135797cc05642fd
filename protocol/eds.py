"""The drive's object dictionary, read from ``gimbal_drive.eds`` (CiA 306 EDS format).

Owns the one reading of the EDS that this project's own code uses (the emulator builds its
object store from it; the master takes scaling defaults and PDO layouts from it). Third-party
masters (python-canopen) read the same file with their own parser; a test checks both agree.
Must not hold runtime values: an :class:`ObjectEntry` is the static description (type,
access, limits, default) of one sub-index.

Why a reader of our own and not ``canopen.import_od``: its REAL32 limits are dropped (it
parses LowLimit/HighLimit as integers only), and the emulator needs frozen, typed entries it
can precompute its fast paths from.
"""

from __future__ import annotations

import configparser
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from protocol.datatypes import DataType, Value, data_type

__all__ = ["EDS_PATH", "EdsError", "ObjectEntry", "ObjectInfo", "Dictionary", "load_dictionary"]

EDS_PATH = Path(__file__).with_name("gimbal_drive.eds")

VAR, ARRAY, RECORD = 0x7, 0x8, 0x9
ACCESS_TYPES = ("ro", "wo", "rw", "rwr", "rww", "const")
_NODEID = re.compile(r"\$NODEID", re.IGNORECASE)


class EdsError(ValueError):
    """The EDS file is malformed; the message names the section and key."""


@dataclass(frozen=True)
class ObjectEntry:
    """Static description of one sub-index (a VAR object is its own sub-index 0)."""

    index: int
    subindex: int
    name: str
    dtype: DataType
    access: str
    pdo_mappable: bool
    low: float | None
    high: float | None
    default: Value
    object_name: str  # name of the object this sub-index belongs to

    @property
    def readable(self) -> bool:
        return self.access != "wo"

    @property
    def writable(self) -> bool:
        return self.access in ("wo", "rw", "rwr", "rww")

    @property
    def key(self) -> tuple[int, int]:
        return (self.index, self.subindex)

    @property
    def mapping_value(self) -> int:
        """The 32-bit PDO mapping entry (index << 16 | subindex << 8 | bit length)."""
        return (self.index << 16) | (self.subindex << 8) | self.dtype.bits

    def check_range(self, value: Value) -> str | None:
        """None if ``value`` is inside [low, high]; else "high" or "low" (for the abort code)."""
        if isinstance(value, bytes | str):
            return None
        if self.high is not None and value > self.high:
            return "high"
        if self.low is not None and value < self.low:
            return "low"
        if value != value:  # NaN: neither too high nor too low, still not acceptable
            return "high"
        return None


@dataclass(frozen=True)
class ObjectInfo:
    """One index: its name, CiA 306 object type and its sub-indices in order."""

    index: int
    name: str
    object_type: int
    subindices: tuple[int, ...]


@dataclass(frozen=True)
class Dictionary(Mapping[tuple[int, int], ObjectEntry]):
    """All entries of the EDS for one node id, keyed by (index, subindex)."""

    node_id: int
    entries: Mapping[tuple[int, int], ObjectEntry]
    objects: Mapping[int, ObjectInfo]
    device_info: Mapping[str, str] = field(default_factory=dict)

    def __getitem__(self, key: tuple[int, int]) -> ObjectEntry:
        return self.entries[key]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def entry(self, index: int, subindex: int = 0) -> ObjectEntry:
        """The entry at ``index:subindex``; KeyError naming it when absent."""
        try:
            return self.entries[(index, subindex)]
        except KeyError:
            raise KeyError(f"object 0x{index:04X}:{subindex:02X} is not in the dictionary"
                           ) from None

    def default(self, index: int, subindex: int = 0) -> Value:
        return self.entry(index, subindex).default


def _int(text: str, where: str) -> int:
    try:
        return int(text.strip(), 0)
    except ValueError:
        raise EdsError(f"{where}: {text!r} is not an integer") from None


def _value(text: str, dtype: DataType, node_id: int, where: str) -> Value:
    text = text.strip()
    if not dtype.numeric:
        if dtype.name == "VISIBLE_STRING":
            return text
        try:
            return bytes.fromhex(text)
        except ValueError:
            raise EdsError(f"{where}: {text!r} is not hex bytes") from None
    if dtype.is_float:
        try:
            return float(text)
        except ValueError:
            raise EdsError(f"{where}: {text!r} is not a number") from None
    extra = 0
    if _NODEID.search(text):
        extra = node_id
        text = _NODEID.sub("", text).strip().strip("+").strip() or "0"
    raw = _int(text, where) + extra
    if dtype.lo < 0 and raw > dtype.hi:  # hex spelling of a negative number
        raw -= 1 << dtype.bits
    return raw


def _entry(cp: configparser.RawConfigParser, section: str, index: int, subindex: int,
           node_id: int, object_name: str) -> ObjectEntry:
    def get(key: str, fallback: str | None = None) -> str:
        if cp.has_option(section, key):
            return cp.get(section, key)
        if fallback is not None:
            return fallback
        raise EdsError(f"[{section}]: missing {key}")

    try:
        dtype = data_type(_int(get("DataType"), f"[{section}] DataType"))
    except ValueError as exc:
        raise EdsError(f"[{section}] DataType: {exc}") from None
    access = get("AccessType").strip().lower()
    if access not in ACCESS_TYPES:
        raise EdsError(f"[{section}] AccessType: {access!r} is not one of {ACCESS_TYPES}")
    limits: list[float | None] = []
    for key in ("LowLimit", "HighLimit"):
        text = get(key, "").strip()
        if not text:
            limits.append(None)
            continue
        lim = _value(text, dtype, node_id, f"[{section}] {key}")
        if isinstance(lim, bytes | str):
            raise EdsError(f"[{section}] {key}: limits need a numeric type")
        limits.append(float(lim))
    default = _value(get("DefaultValue", "0" if dtype.numeric else ""), dtype, node_id,
                     f"[{section}] DefaultValue")
    entry = ObjectEntry(
        index=index, subindex=subindex, name=get("ParameterName").strip(), dtype=dtype,
        access=access, pdo_mappable=bool(_int(get("PDOMapping", "0"), f"[{section}] PDOMapping")),
        low=limits[0], high=limits[1], default=default, object_name=object_name,
    )
    if entry.check_range(default) is not None:
        raise EdsError(f"[{section}] DefaultValue {default!r} is outside its limits")
    if dtype.numeric:
        try:
            dtype.encode(default)
        except ValueError as exc:
            raise EdsError(f"[{section}] DefaultValue: {exc}") from None
    return entry


def parse_eds(text: str, node_id: int) -> Dictionary:
    """Parse EDS ``text`` with ``$NODEID`` resolved to ``node_id`` (1..127)."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"node id must be 1..127, got {node_id}")
    cp = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=True)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    try:
        cp.read_string(text)
    except configparser.Error as exc:
        raise EdsError(f"EDS syntax: {exc}") from None
    listed: list[int] = []
    for group in ("MandatoryObjects", "OptionalObjects", "ManufacturerObjects"):
        if not cp.has_section(group):
            raise EdsError(f"missing [{group}]")
        count = _int(cp.get(group, "SupportedObjects", fallback="0"), f"[{group}] SupportedObjects")
        for i in range(1, count + 1):
            listed.append(_int(cp.get(group, str(i), fallback=""), f"[{group}] {i}"))
    entries: dict[tuple[int, int], ObjectEntry] = {}
    objects: dict[int, ObjectInfo] = {}
    for index in listed:
        section = f"{index:04X}"
        if not cp.has_section(section):
            raise EdsError(f"object 0x{index:04X} is listed but has no [{section}] section")
        name = cp.get(section, "ParameterName", fallback="").strip()
        otype = _int(cp.get(section, "ObjectType", fallback="0x7"), f"[{section}] ObjectType")
        if otype == VAR:
            entries[(index, 0)] = _entry(cp, section, index, 0, node_id, name)
            objects[index] = ObjectInfo(index, name, otype, (0,))
            continue
        if otype not in (ARRAY, RECORD):
            raise EdsError(f"[{section}] ObjectType 0x{otype:X} is not VAR, ARRAY or RECORD")
        subs = []
        for sec in cp.sections():
            m = re.fullmatch(rf"{section}sub([0-9A-Fa-f]+)", sec, flags=re.IGNORECASE)
            if m:
                sub = int(m.group(1), 16)
                entries[(index, sub)] = _entry(cp, sec, index, sub, node_id, name)
                subs.append(sub)
        if 0 not in subs:
            raise EdsError(f"[{section}] has no sub-index 0")
        subs.sort()
        declared = _int(cp.get(section, "SubNumber", fallback=str(len(subs))),
                        f"[{section}] SubNumber")
        if declared != len(subs):
            raise EdsError(f"[{section}] SubNumber is {declared} but {len(subs)} sub-indices exist")
        objects[index] = ObjectInfo(index, name, otype, tuple(subs))
    info = dict(cp.items("DeviceInfo")) if cp.has_section("DeviceInfo") else {}
    return Dictionary(node_id=node_id, entries=entries, objects=objects, device_info=info)


@lru_cache(maxsize=128)
def load_dictionary(node_id: int, path: Path | None = None) -> Dictionary:
    """The shipped EDS (or ``path``) for ``node_id``; cached, the result is immutable."""
    source = path if path is not None else EDS_PATH
    try:
        text = source.read_text(encoding="latin-1")
    except OSError as exc:
        raise EdsError(f"cannot read EDS {source}: {exc}") from None
    return parse_eds(text, node_id)
