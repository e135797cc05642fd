"""The fieldbus as the cycle's hardware interface: SYNC, TPDOs in, RPDOs out, drive health.

Owns :class:`FieldbusHardware`, the adapter from :class:`gimbal_rt.hardware.Hardware` to the
CiA-402 master. Must not import drive_emulator (the master cannot tell emulated drives from real
ones); the simulated truth, where there is one, comes from an optional callable.

Position targets (mode CSP, the drives' own cascade closing the loop): a master started with
``MasterConfig(mode=Mode.CSP)`` takes :meth:`FieldbusHardware.write_positions` instead of
:meth:`FieldbusHardware.write`; ``position_mode`` says which one the hardware takes.

Frames that could not be the drives' (a TPDO1 that jumps, a duplicate, a spoofed boot-up, a
foreign SYNC, a contradicting heartbeat): never used as measurements (``fresh`` stays False, the
cycle bridges), counted in :meth:`FieldbusHardware.bus_counts` and handed to the cycle as
``bus_spoof`` events by :meth:`FieldbusHardware.bus_report`; so is a TPDO1 of an earlier SYNC
than the last one sent (``stale``, by its SYNC counter: the drive's, late, not used either).
``disabled``: every drive's power stage off (a quick stop's ramps ended), which the cycle
waits for before FAULT.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.fieldbus.master import Cia402Master, FrameTap
from gimbal_rt.hardware import Cause

__all__ = ["FieldbusHardware"]


class FieldbusHardware:
    """``read`` sends SYNC and collects the TPDO1s; ``write`` sends the RPDO torques (CST) and
    ``write_positions`` the RPDO position targets (CSP)."""

    #: The fault-free sensors: a simulation's (gimbal_rt.sim.hardware sets them), else none.
    q_clean: list[float] | None = None
    qd_clean: list[float] | None = None

    def __init__(self, master: Cia402Master,
                 truth: Callable[[], tuple[float, ...]] | None = None) -> None:
        self.master = master
        self.q_meas = master.q  # the master updates these lists in place at every sync()
        self.qd_meas = master.qd
        self.fresh = master.fresh
        #: Torque each drive reports applying (N m, TPDO2: on change, at most every 10 ms).
        self.tau_actual = master.tau_actual
        self.position_mode = master.csp
        self._truth = truth

    def read(self, k: int) -> None:
        self.master.sync()

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        self.master.send_torques(tau)

    def write_positions(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        """Position targets (rad) for the drives' cascades; they act from the next SYNC on."""
        self.master.send_positions(q_ref)

    def idle(self) -> None:
        """Between cycles: book the frames received since ``write`` (gimbal_rt.hardware)."""
        self.master.book_pending()

    def truth(self) -> tuple[float, ...] | None:
        return self._truth() if self._truth is not None else None

    def health(self) -> Cause | None:
        return self.master.health()

    def quick_stop(self) -> None:
        self.master.quick_stop()

    def enable(self) -> None:
        self.master.enable()

    @property
    def enable_error(self) -> str | None:
        """Why the last ``enable`` failed at once (re-configuring a drive), None if it did not:
        the cycle's answer to the command then says so."""
        return self.master.enable_error

    @property
    def enabled(self) -> bool:
        return self.master.enabled

    @property
    def disabled(self) -> bool:
        """Every drive's power stage off (the quick stop's ramps ended, brakes engaged)."""
        return self.master.disabled

    def drive_states(self) -> tuple[str, ...]:
        return self.master.drive_states()

    @property
    def frame_tap(self) -> FrameTap | None:
        """Called for every frame sent and received (monotonic s, id, data, is_rx); O(1)."""
        return self.master.frame_tap

    @frame_tap.setter
    def frame_tap(self, tap: FrameTap | None) -> None:
        self.master.frame_tap = tap

    @property
    def torque_quantum(self) -> tuple[float, ...]:
        """The resolution of the torques written (N m per axis), from the drives' 0x6076."""
        return self.master.torque_quantum

    def bus_counts(self) -> dict[str, object]:
        """Frames that could not be the drives' (Cia402Master.bus_counts), for the status."""
        return self.master.bus_counts()

    def bus_report(self) -> list[tuple[str, int | None, int, int]]:
        """(what, node, count since, total) counted since the last call (the cycle's
        ``bus_spoof`` events, once a second at most)."""
        return self.master.bus_report()

    @property
    def missed(self) -> int:
        """TPDO1s that did not arrive in their cycle so far."""
        return self.master.missed

    def close(self) -> None:
        self.master.shutdown()
