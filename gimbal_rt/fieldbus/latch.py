"""The first stop cause of the master, latched: the one object every CANopen service sets.

Owns :class:`CauseLatch`. The services (the link's sends, EMCY, the boot watch, the CiA-402
walk, the TPDO1 freshness, the heartbeat consumer) test ``latch.cause is None`` before they
build a :class:`gimbal_rt.hardware.Cause`, so that a standing cause costs nothing per cycle.
Must not know how a cause is reported (the cycle's business).
"""

from __future__ import annotations

from gimbal_rt.hardware import Cause

__all__ = ["CauseLatch"]


class CauseLatch:
    """``cause``: None while all is well, else the first cause seen (until cleared)."""

    __slots__ = ("cause",)

    def __init__(self) -> None:
        self.cause: Cause | None = None
