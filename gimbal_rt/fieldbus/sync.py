"""The SYNC producer: the SYNC frame with its CiA-301 counter, and the SYNCs the master hears.

Owns the SYNC message (one, reused: no allocation per cycle), its counter (1..``overflow``,
written to each drive's 0x1019 at start-up), the highest counter sent so far, the SYNCs sent
(``k``), and on a bus that echoes a sender's frames the echoes still owed; a SYNC that is no
echo of ours is ``foreign``. Must not send (the link does) nor judge TPDOs (pdo.py reads
``cnt`` / ``cnt_top``).
"""

from __future__ import annotations

import can

from protocol.cia301 import SYNC

__all__ = ["SyncProducer"]


class SyncProducer:
    def __init__(self, overflow: int, echoes: bool) -> None:
        self.msg = can.Message(arbitration_id=SYNC, data=bytearray(1), is_extended_id=False)
        self.k = 0  # SYNCs sent by the cycle (sync())
        self.cnt = 0  # counter of the last SYNC sent (1..overflow; 0: none yet)
        self.cnt_top = 0  # the highest counter sent so far (overflow once it wrapped)
        self.overflow = overflow
        self.echoes = echoes
        self.owed = 0  # own SYNCs whose echo has not come back yet (echoing bus only)
        self.foreign = 0  # SYNCs this master did not send

    def next(self) -> can.Message:
        """The next SYNC to send (its counter advanced)."""
        c = self.cnt = 1 if self.cnt >= self.overflow else self.cnt + 1
        if c > self.cnt_top:
            self.cnt_top = c
        self.msg.data[0] = c
        if self.echoes:  # its echo is ours; at most two owed (an echo lost is not a debt)
            self.owed = self.owed + 1 if self.owed < 2 else 2
        return self.msg

    def heard(self) -> None:
        """A SYNC on the bus: the echo of our own, or someone else's."""
        if self.owed > 0:
            self.owed -= 1  # the echo of our own
        else:
            self.foreign += 1
