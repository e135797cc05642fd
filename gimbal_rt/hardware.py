"""The hardware interface of the control cycle: ``read`` -> (controller update) -> ``write``.

Owns the contract between the 1 kHz cycle and whatever sits below it, as ros2_control's
hardware interfaces do: the busless model (gimbal_rt.sim.hardware), the CiA-402 fieldbus master
(gimbal_rt.fieldbus.hardware) on an embedded, emulated or real bus. The controller and the cycle
cannot tell them apart. Must not know about controllers, references or logging.

Timing, the same for every implementation (DESIGN.md "One cycle"): ``read(k)`` is SYNC k, the
measurements latched then; ``write(tau)`` hands over the torques computed from them, which act
from SYNC k+1 on (one cycle of delay).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

__all__ = ["Hardware"]


class Hardware(Protocol):
    #: Measured joint angles (rad) and rates (rad/s) of the last ``read``, updated in place.
    q_meas: list[float]
    qd_meas: list[float]
    #: Resolution (N m per axis) of the torques ``write`` can carry, None if exact.
    torque_quantum: tuple[float, ...] | None

    def read(self, k: int) -> None:
        """SYNC ``k``: latch the sensors into ``q_meas`` / ``qd_meas``."""

    def write(self, tau: Sequence[float]) -> None:
        """The torques (N m) computed in this cycle; they act from the next SYNC on."""

    def truth(self) -> tuple[float, ...] | None:
        """True (q, qd) at the last SYNC where the hardware is simulated, else None."""

    def close(self) -> None:
        """Release the hardware (zero torque, drives disabled where there are drives)."""
