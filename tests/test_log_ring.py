"""gimbal_rt.log.ring.RowRing: rows in order, a full ring refuses and counts, and a slot whose
bytes do not match its check word (a torn or not yet visible write, as a weakly ordered CPU may
show the consumer) is never handed on: ``take`` stops before it and takes it once it is whole.
The check word is zlib's CRC-32 (not the project's), so the expected values are computed here
with zlib directly."""

from __future__ import annotations

import struct
import zlib

import numpy as np

from gimbal_rt.log.ring import STUCK_TAKES, RowRing


def _rows(n: int, width: int, k0: int = 0) -> list[tuple[float, ...]]:
    return [tuple(float(k * 10 + j) for j in range(width)) for k in range(k0, k0 + n)]


def test_rows_in_order_and_a_full_ring_counts_drops() -> None:
    ring = RowRing(4, 3, shared=False)
    rows = _rows(6, 3)
    assert [ring.put(r) for r in rows] == [True] * 4 + [False] * 2
    assert ring.dropped == 2
    np.testing.assert_array_equal(ring.take(), np.array(rows[:4]))
    assert ring.put(rows[4]) and ring.pending() == 1
    np.testing.assert_array_equal(ring.take(), np.array(rows[4:5]))  # across the wrap


def test_check_word_is_crc32_of_the_row_seeded_with_its_index() -> None:
    ring = RowRing(8, 3, shared=False)
    rows = _rows(3, 3)
    for r in rows:
        ring.put(r)
    for i, r in enumerate(rows):
        assert int(ring._checks[i]) == zlib.crc32(struct.pack("=3d", *r), i)


def test_a_torn_slot_is_not_taken_until_whole_shared_memory() -> None:
    ring = RowRing(8, 3, shared=True)
    try:
        rows = _rows(5, 3)
        for r in rows:
            ring.put(r)
        good = float(ring.rows[2, 1])
        ring.rows[2, 1] = -1.0  # the consumer sees half of row 2's bytes
        got = ring.take()
        np.testing.assert_array_equal(got, np.array(rows[:2]))
        assert ring.retries == 1 and ring.pending() == 3
        assert len(ring.take()) == 0  # still torn: nothing handed on
        ring.rows[2, 1] = good  # the rest of the write becomes visible
        np.testing.assert_array_equal(ring.take(), np.array(rows[2:]))
        assert ring.lost == 0
    finally:
        ring.release()


def test_a_slot_that_never_becomes_whole_is_skipped_as_lost() -> None:
    ring = RowRing(8, 2, shared=False)
    rows = _rows(2, 2)
    for r in rows:
        ring.put(r)
    ring.rows[0, 0] = 12345.0
    for _ in range(STUCK_TAKES - 1):
        assert len(ring.take()) == 0
    assert len(ring.take()) == 0 and ring.lost == 1
    np.testing.assert_array_equal(ring.take(), np.array(rows[1:]))
