"""The expedited SDO client of the master (CiA 301): one request, its answer, its abort code.

Owns :class:`MasterError` (what every start-up step raises) and :class:`SdoClient`: the
request frames, the check that the answer is for the object asked (two devices on one node
id, a late answer), the abort codes in words, the values decoded with the EDS's data types,
and the naming of node, step and object every error carries. Must not send or wait by itself:
the link (link.py) does, booking the other frames on the way.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

import can

from protocol.cia301 import ABORT_TEXT, SDO_RX, SDO_TX, Abort
from protocol.eds import Dictionary

__all__ = ["MasterError", "SdoClient"]

_SDO_HEAD = struct.Struct("<BHB")


class MasterError(ValueError):
    """The drives could not be brought up or answered wrongly; the message names node, step and
    object. A ValueError: a user-caused failure (wiring, node ids, drives off), so the CLI turns
    it into one line on stderr and exit code 2. ``abort``: the SDO abort code, if that was it."""

    def __init__(self, message: str, abort: int | None = None) -> None:
        super().__init__(message)
        self.abort = abort


class SdoClient:
    """Expedited upload / download to the nodes of ``dictionaries`` through ``send`` /
    ``wait`` (the link's)."""

    def __init__(self, dictionaries: dict[int, Dictionary],
                 send: Callable[[int, bytes], None],
                 wait: Callable[[Callable[[can.Message], bool], str], can.Message]) -> None:
        self.dictionaries = dictionaries
        self._send = send
        self._wait = wait

    def what(self, node: int, index: int, sub: int, step: str) -> str:
        """"node N, step, 0xIIII:SS name": the start of every error of this object."""
        try:
            name = self.dictionaries[node].entry(index, sub).name
        except KeyError:
            name = "not in the EDS"
        return f"node {node}, {step}, 0x{index:04X}:{sub:02X} {name}"

    def request(self, node: int, request: bytes, index: int, sub: int, step: str) -> bytes:
        what = self.what(node, index, sub, step)
        self._send(SDO_RX + node, request)
        cob = SDO_TX + node
        r = self._wait(lambda m: m.arbitration_id == cob, what)
        data = bytes(r.data)
        if len(data) != 8:
            raise MasterError(f"{what}: SDO answer of {len(data)} bytes (CiA 301: 8)")
        if data[0] == 0x80 or data[0] >> 5 in (2, 3):
            _c, idx, sx = _SDO_HEAD.unpack_from(data)
            if (idx, sx) != (index, sub):
                raise MasterError(
                    f"{what}: an SDO answer for 0x{idx:04X}:{sx:02X} came instead: two devices "
                    f"answer as node {node}, or a late answer to an earlier request")
        if data[0] == 0x80:
            code = struct.unpack_from("<I", data, 4)[0]
            try:
                text = ABORT_TEXT[Abort(code)]
            except ValueError:
                text = "unknown abort code"
            raise MasterError(f"{what}: SDO abort 0x{code:08X} ({text})", abort=code)
        return data

    def read(self, node: int, index: int, sub: int, step: str = "read") -> int:
        entry = self.dictionaries[node].entry(index, sub)
        data = self.request(node, bytes((0x40,)) + _SDO_HEAD.pack(0, index, sub)[1:] + bytes(4),
                            index, sub, step)
        if data[0] & 0xE3 != 0x43:
            raise MasterError(f"{self.what(node, index, sub, step)}: not an expedited upload "
                              f"(command byte 0x{data[0]:02X})")
        size = 4 - ((data[0] >> 2) & 3)
        value = entry.dtype.decode(data[4:4 + size])
        if not isinstance(value, int):
            raise MasterError(f"{self.what(node, index, sub, step)}: not an integer")
        return value

    def write(self, node: int, index: int, sub: int, value: int, step: str = "write") -> None:
        entry = self.dictionaries[node].entry(index, sub)
        data = entry.dtype.encode(value)
        cs = 0x23 | (4 - len(data)) << 2
        r = self.request(node, bytes((cs,)) + _SDO_HEAD.pack(0, index, sub)[1:]
                         + data.ljust(4, b"\0"), index, sub, step)
        if r[0] != 0x60:
            raise MasterError(f"{self.what(node, index, sub, step)}: unexpected SDO answer "
                              f"(command byte 0x{r[0]:02X})")
