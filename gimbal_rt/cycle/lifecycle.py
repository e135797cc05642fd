"""The lifecycle states of the cycle (docs/design.md "Cycle"): what the gimbal is doing.

Owns :class:`State` and the numeric code of each state in the record's ``state`` column.
BOOTING (drives not yet enabled) -> HOLDING (at rest on its reference) <-> MOVING (a goal or a
sine moves the reference); a health cause -> QUICK_STOPPED (quick stop requested) -> FAULT
(drives disabled); ``fault_reset`` / ``enable`` -> HOLDING at the current pose once the drives
are enabled again. A controlled stop (the ``stop`` command, SIGTERM, an exception in the cycle):
HOLDING / MOVING -> STOPPING (the reference decelerates to rest within the planner's limits, the
loop still closed) -> HOLDING (``stop``) or, to disable, QUICK_STOPPED -> FAULT. The reactions
live in gimbal_rt.cycle.cycle. Must not act on hardware.
"""

from __future__ import annotations

import enum

__all__ = ["State", "STATE_CODES", "state_from_code"]


class State(enum.Enum):
    BOOTING = "booting"
    HOLDING = "holding"
    MOVING = "moving"
    QUICK_STOPPED = "quick-stopped"
    FAULT = "fault"
    STOPPING = "stopping"  # last: the record codes of the others stay as they were

    @property
    def code(self) -> float:
        """The value of the record's ``state`` column."""
        return STATE_CODES[self]

    @property
    def running(self) -> bool:
        """True where the controller closes the loop on a goal's reference (HOLDING, MOVING;
        STOPPING closes it too, on its stop reference, and takes no goals)."""
        return self is State.HOLDING or self is State.MOVING


STATE_CODES: dict[State, float] = {s: float(i) for i, s in enumerate(State)}
_BY_CODE = {int(v): s for s, v in STATE_CODES.items()}


def state_from_code(code: float) -> State:
    """The state whose record code is ``code`` (ValueError naming it otherwise)."""
    try:
        return _BY_CODE[int(code)]
    except (KeyError, ValueError, OverflowError):
        raise ValueError(f"state: unknown code {code!r}") from None
