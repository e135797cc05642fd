"""The fieldbus as the cycle's hardware interface: SYNC, TPDOs in, RPDOs out.

Owns :class:`FieldbusHardware`, the adapter from :class:`gimbal_rt.hardware.Hardware` to the
CiA-402 master. Must not import drive_emulator (the master cannot tell emulated drives from real
ones); the simulated truth, where there is one, comes from an optional callable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.fieldbus.master import Cia402Master

__all__ = ["FieldbusHardware"]


class FieldbusHardware:
    """``read`` sends SYNC and collects the TPDO1s; ``write`` sends the RPDO1 torques."""

    def __init__(self, master: Cia402Master,
                 truth: Callable[[], tuple[float, ...]] | None = None) -> None:
        self.master = master
        self.q_meas = master.q  # the master updates these lists in place at every sync()
        self.qd_meas = master.qd
        self._truth = truth

    def read(self, k: int) -> None:
        self.master.sync()

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        self.master.send_torques(tau)

    def truth(self) -> tuple[float, ...] | None:
        return self._truth() if self._truth is not None else None

    @property
    def torque_quantum(self) -> tuple[float, ...]:
        """The resolution of the torques written (N m per axis), from the drives' 0x6076."""
        return self.master.torque_quantum

    @property
    def missed(self) -> int:
        """TPDO1s that did not arrive in their cycle so far."""
        return self.master.missed

    def close(self) -> None:
        self.master.shutdown()
