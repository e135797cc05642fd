"""A single-producer single-consumer ring of float64 rows, in shared memory or in-process.

Owns :class:`RowRing`: the bounded queue between the cycle (producer: :meth:`RowRing.put`, a
bounds check, a row copy and a CRC of it, no lock, no system call) and the log writer
(consumer: :meth:`RowRing.take`), which may live in another process
(``multiprocessing.shared_memory``) or in a thread of this one (plain numpy memory).

Counters (int64, in the same memory): ``head`` (rows written; only the producer stores it),
``tail`` (rows consumed; only the consumer stores it), ``dropped`` (rows refused because the
ring was full; producer), ``closed`` (producer is done).

Ordering. The producer writes the slot, then ``head``; the consumer reads ``head``, then the
slots. x86-64's total store order (and its loads not passing older loads) makes a consumer that
sees the new ``head`` see the row too. A weakly ordered CPU (ARM, POWER) gives no such promise:
the ``head`` store, or the slot's own bytes, may become visible to the other process in any
order, and Python cannot issue the fence that would forbid it. So each slot carries, after its
row, a check word: ``crc32(row bytes, seed = row index mod 2**32)`` (zlib's, over the bytes just
packed: one C call per row). The consumer recomputes it for the index it expects and takes rows
only up to the first slot that does not match: a slot not yet (fully) visible, or torn, is left
for the next ``take`` (counted in ``retries``), never handed on. What this does not cover:
a CRC-32 collision (2**-32 per torn read), and on a weakly ordered CPU the consumer's ``tail``
store overtaking its own reads of a slot, so that the producer overwrites a row still being
copied: that row then fails its check for good, which ``take`` reports by skipping it after
``STUCK_TAKES`` failed attempts and counting it in ``lost`` (never seen on x86-64, where it
cannot happen).
Must not know what the columns mean.
"""

from __future__ import annotations

import struct
import zlib
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["RowRing", "STUCK_TAKES"]

_HEAD, _TAIL, _DROPPED, _CLOSED = range(4)
_CTR_BYTES = 64  # four int64 counters, padded
_SEED_MASK = 0xFFFFFFFF
#: ``take`` calls a slot may fail its check before it is skipped as lost (see the docstring).
STUCK_TAKES = 1000


class RowRing:
    """``capacity`` rows of ``width`` float64 each (capacity rounded up to a power of two)."""

    def __init__(self, capacity: int, width: int, shared: bool = True,
                 name: str | None = None) -> None:
        cap = 1
        while cap < capacity:
            cap *= 2
        self.capacity = cap
        self.width = width
        self._mask = cap - 1
        self._stride = width + 1  # the row, then its check word (uint64 holding a crc32)
        nbytes = _CTR_BYTES + cap * self._stride * 8
        self._shm: shared_memory.SharedMemory | None = None
        buf: Any
        if name is not None:  # attach (the consumer in the writer process, spawned by us:
            # it shares our resource tracker, so its exit does not unlink the memory)
            self._shm = shared_memory.SharedMemory(name=name)
            buf = self._shm.buf
            self._owner = False
        elif shared:
            self._shm = shared_memory.SharedMemory(create=True, size=nbytes)
            buf = self._shm.buf
            self._owner = True
        else:
            buf = bytearray(nbytes)
            self._owner = True
        self.ctr: NDArray[np.int64] = np.ndarray((4,), dtype=np.int64, buffer=buf)
        self._slots: NDArray[np.float64] = np.ndarray((cap, self._stride), dtype=np.float64,
                                                      buffer=buf, offset=_CTR_BYTES)
        #: The rows (a view: column ``width`` of each slot is its check word, not shown).
        self.rows: NDArray[np.float64] = self._slots[:, :width]
        self._checks: NDArray[np.uint64] = np.ndarray(
            (cap,), dtype=np.uint64, buffer=buf, offset=_CTR_BYTES + width * 8,
            strides=(self._stride * 8,))
        if self._owner:
            self.ctr[:] = 0
        self._head = int(self.ctr[_HEAD])  # the producer's own copy
        # The producer's path in plain C calls: counters and check words through int64 /
        # uint64 memoryviews (Python ints, no numpy scalars), a row through one
        # struct.pack_into, its CRC through zlib.crc32 on a slice of the same memory.
        self._buf = buf
        self._mv = memoryview(buf)
        self._cv = self._mv[:_CTR_BYTES].cast("q")
        self._qv = self._mv[_CTR_BYTES:].cast("Q")
        self._pack = struct.Struct(f"={width}d").pack_into
        self._row_bytes = width * 8
        self._slot_bytes = self._stride * 8
        #: Consumer: takes that stopped at a slot failing its check; rows skipped as lost.
        self.retries = 0
        self.lost = 0
        self._stuck = 0

    @property
    def name(self) -> str | None:
        return self._shm.name if self._shm is not None else None

    # ------------------------------------------------------------------ producer
    def put(self, row: Any) -> bool:
        """Copy ``row`` in; False (and ``dropped`` + 1) when the ring is full."""
        h = self._head
        cv = self._cv
        if h - cv[_TAIL] >= self.capacity:
            cv[_DROPPED] += 1
            return False
        slot = h & self._mask
        off = _CTR_BYTES + slot * self._slot_bytes
        self._pack(self._buf, off, *row)
        self._qv[slot * self._stride + self.width] = zlib.crc32(
            self._mv[off:off + self._row_bytes], h & _SEED_MASK)
        self._head = h + 1
        cv[_HEAD] = h + 1
        return True

    def unput_drop(self) -> None:
        """Take back the drop count of a refused ``put`` that the caller will retry."""
        self._cv[_DROPPED] -= 1

    def close_producer(self) -> None:
        self._cv[_CLOSED] = 1

    # ------------------------------------------------------------------ consumer
    def take(self, limit: int | None = None) -> NDArray[np.float64]:
        """The rows written since the last take (a copy, oldest first), at most ``limit``,
        up to the first whose check word does not match (see the module docstring)."""
        ctr = self.ctr
        t = int(ctr[_TAIL])
        h = int(ctr[_HEAD])
        n = h - t
        if limit is not None:
            n = min(n, limit)
        if n <= 0:
            return self.rows[:0].copy()
        a = t & self._mask
        if a + n <= self.capacity:
            block = self._slots[a:a + n].copy()
        else:
            first = self.capacity - a
            block = np.concatenate((self._slots[a:], self._slots[:n - first]))
        out = block[:, :self.width]
        checks = block[:, self.width].view(np.uint64)
        crc = zlib.crc32
        for i in range(n):
            if crc(out[i].tobytes(), (t + i) & _SEED_MASK) != int(checks[i]):
                self.retries += 1
                n = i
                break
        if n == 0:  # the oldest slot failed its check again
            self._stuck += 1
            if self._stuck >= STUCK_TAKES:  # overwritten under us: skip it
                self._stuck = 0
                self.lost += 1
                ctr[_TAIL] = t + 1
            return self.rows[:0].copy()
        self._stuck = 0
        ctr[_TAIL] = t + n
        return np.ascontiguousarray(out[:n])

    def pending(self) -> int:
        return int(self.ctr[_HEAD] - self.ctr[_TAIL])

    @property
    def dropped(self) -> int:
        return int(self.ctr[_DROPPED])

    @property
    def closed(self) -> bool:
        return bool(self.ctr[_CLOSED])

    def release(self) -> None:
        """Detach (and, for the creator, free) the shared memory."""
        shm, self._shm = self._shm, None
        if shm is None:
            return
        # Drop our views first: SharedMemory.close refuses while numpy exports the buffer.
        self.ctr = np.zeros(4, dtype=np.int64)
        self.rows = np.zeros((0, self.width))
        self._slots = np.zeros((0, self._stride))
        self._checks = np.zeros(0, dtype=np.uint64)
        self._cv.release()
        self._qv.release()
        self._mv.release()
        self._buf = bytearray(0)
        shm.close()
        if self._owner:
            shm.unlink()
