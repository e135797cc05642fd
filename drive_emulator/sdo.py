"""SDO server protocol of one node: expedited and segmented upload/download (CiA 301 7.2.4).

Owns the framing and the transfer state (one transfer at a time, as the protocol allows);
all access rules and abort causes of the objects themselves come from ``objects.ObjectStore``.
:meth:`SdoServer.handle` takes the 8 data bytes of a request and returns the 8-byte response
(or None when none is due: a client's abort, or a frame that is not a well-formed SDO
request). Block transfer is answered with abort 0x05040001, as CiA 301 allows a server that
does not implement it. Pure: no bus, no clock (there is no SDO timeout; a new initiate
replaces a transfer left open).
"""

from __future__ import annotations

import struct

from drive_emulator.objects import ObjectStore, SdoAbort
from protocol.cia301 import Abort

__all__ = ["SdoServer", "MAX_SEGMENTED"]

MAX_SEGMENTED = 1024  # bytes accepted in one segmented download
_HEAD = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBI")
_SIZE = struct.Struct("<BHBI")
_IDLE, _DOWNLOAD, _UPLOAD = 0, 1, 2


class SdoServer:
    __slots__ = ("_store", "_state", "_index", "_sub", "_buf", "_pos", "_toggle", "_size")

    def __init__(self, store: ObjectStore) -> None:
        self._store = store
        self._state = _IDLE
        self._index = 0
        self._sub = 0
        self._buf = bytearray()
        self._pos = 0
        self._toggle = 0
        self._size = -1

    def reset(self) -> None:
        self._state = _IDLE
        self._buf = bytearray()

    def handle(self, data: bytes | bytearray) -> bytes | None:
        """The response to request ``data`` (an abort for every failure), or None."""
        if len(data) != 8:
            return None  # CiA 301: SDO frames have 8 bytes; anything else is not a request
        cs = data[0]
        ccs = cs >> 5
        try:
            if ccs == 1:
                return self._initiate_download(cs, data)
            if ccs == 0:
                return self._download_segment(cs, data)
            if ccs == 2:
                return self._initiate_upload(data)
            if ccs == 3:
                return self._upload_segment(cs)
            if ccs == 4:
                self._state = _IDLE  # the client aborted: no answer
                return None
            if ccs in (5, 6):  # block upload / download: not implemented
                self._index, self._sub = data[1] | data[2] << 8, data[3]
            raise SdoAbort(Abort.COMMAND)
        except SdoAbort as exc:
            self._state = _IDLE
            return _ABORT.pack(0x80, self._index, self._sub, exc.code)

    def _initiate_download(self, cs: int, data: bytes | bytearray) -> bytes:
        _c, index, sub = _HEAD.unpack_from(data)
        self._index, self._sub = index, sub
        self._state = _IDLE
        store = self._store
        if cs & 0x02:  # expedited
            if cs & 0x01:
                payload = bytes(data[4:8 - ((cs >> 2) & 0x3)])
            else:
                # size not indicated: the object's own length (at most the 4 bytes sent)
                size = store.size_of(index, sub)
                payload = bytes(data[4:4 + size]) if 0 < size <= 4 else bytes(data[4:8])
            store.sdo_write(index, sub, payload)
            return _HEAD.pack(0x60, index, sub) + b"\0\0\0\0"
        # segmented: check what can be checked now, so a bad request fails at once
        slot = store.find(index, sub)
        entry = store.entry(slot)
        if not entry.writable:
            raise SdoAbort(Abort.READ_ONLY)
        size = -1
        if cs & 0x01:
            size = struct.unpack_from("<I", data, 4)[0]
            if entry.dtype.numeric and size != entry.dtype.size:
                raise SdoAbort(Abort.LENGTH_HIGH if size > entry.dtype.size else Abort.LENGTH_LOW)
            if size > MAX_SEGMENTED:
                raise SdoAbort(Abort.OUT_OF_MEMORY)
        self._size = size
        self._buf = bytearray()
        self._toggle = 0
        self._state = _DOWNLOAD
        return _HEAD.pack(0x60, index, sub) + b"\0\0\0\0"

    def _download_segment(self, cs: int, data: bytes | bytearray) -> bytes:
        if self._state != _DOWNLOAD:
            raise SdoAbort(Abort.COMMAND)
        toggle = cs & 0x10
        if toggle != self._toggle:
            raise SdoAbort(Abort.TOGGLE)
        n = (cs >> 1) & 0x7
        self._buf += data[1:8 - n]
        if len(self._buf) > MAX_SEGMENTED:
            raise SdoAbort(Abort.OUT_OF_MEMORY)
        self._toggle ^= 0x10
        if cs & 0x01:  # last segment
            self._state = _IDLE
            if self._size >= 0 and len(self._buf) != self._size:
                raise SdoAbort(Abort.LENGTH)
            self._store.sdo_write(self._index, self._sub, bytes(self._buf))
        return bytes((0x20 | toggle, 0, 0, 0, 0, 0, 0, 0))

    def _initiate_upload(self, data: bytes | bytearray) -> bytes:
        _c, index, sub = _HEAD.unpack_from(data)
        self._index, self._sub = index, sub
        self._state = _IDLE
        value = self._store.sdo_read(index, sub)
        n = len(value)
        if n == 0:
            raise SdoAbort(Abort.NO_DATA)
        if n <= 4:
            return _HEAD.pack(0x43 | (4 - n) << 2, index, sub) + value + bytes(4 - n)
        self._buf = bytearray(value)
        self._pos = 0
        self._toggle = 0
        self._state = _UPLOAD
        return _SIZE.pack(0x41, index, sub, n)

    def _upload_segment(self, cs: int) -> bytes:
        if self._state != _UPLOAD:
            raise SdoAbort(Abort.COMMAND)
        toggle = cs & 0x10
        if toggle != self._toggle:
            raise SdoAbort(Abort.TOGGLE)
        chunk = self._buf[self._pos:self._pos + 7]
        self._pos += len(chunk)
        last = self._pos >= len(self._buf)
        self._toggle ^= 0x10
        if last:
            self._state = _IDLE
        head = toggle | (7 - len(chunk)) << 1 | (1 if last else 0)
        return bytes((head,)) + bytes(chunk) + bytes(7 - len(chunk))
