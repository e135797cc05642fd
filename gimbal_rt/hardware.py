"""The hardware interface of the control cycle: ``read`` -> (controller update) -> ``write``.

Owns the contract between the 1 kHz cycle (gimbal_rt.cycle) and whatever sits below it, as
ros2_control's hardware interfaces do: the busless model (gimbal_rt.sim.hardware), the CiA-402
fieldbus master (gimbal_rt.fieldbus.hardware) on an embedded, emulated or real bus. The
controller and the cycle cannot tell them apart. Must not know about controllers, references or
logging.

Timing, the same for every implementation (docs/design.md "One cycle"): ``read(k)`` is SYNC k,
the measurements latched then; ``write(tau)`` hands over the torques computed from them, which
act from SYNC k+1 on (one cycle of delay).

Health, the same for every implementation: ``fresh`` says per axis whether this cycle's
measurement arrived (the cycle bridges a stale one); ``health()`` names the cause of a stop
(None while all is well); ``quick_stop()`` and ``enable()`` only request (non-blocking), the
hardware progresses with each read/write; ``enabled`` says when the drives follow torques
again. Every call here is cheap: the cycle makes them every cycle.

Every member below is part of the protocol (the cycle calls each one directly, so mypy checks
every implementation); where a hardware has nothing to say, its trivial answer is given:

- ``idle()``, called by the cycle once its row is out and before it waits for the next
  deadline: bounded work that need not be on the timed path (the fieldbus books the frames
  that came in since ``write``, such as the bus's echo of the frames it just sent, so that the
  next ``read`` sends its SYNC without first reading them). It never waits. Else: nothing.
- ``bus_counts()`` / ``bus_report()``: frames that cannot be the drives' (a fieldbus), for the
  status and the ``bus_spoof`` events. Else: None / [].
- ``enable_error`` (why the last ``enable`` failed at once, else None) and ``disabled`` (every
  power stage off: the quick stop's ramps ended; a hardware without ramps: not ``enabled``).
- ``q_clean`` / ``qd_clean``: the fault-free sensors (simulation only, for the FTC's open-loop
  estimation test), else None; ``sensors`` (the sensor model, for the summary) stays optional.
- The drives' own cascade (mode "drive-pid", CiA-402 CSP): ``position_mode`` True,
  ``write_positions(q_ref)`` instead of ``write(tau)`` (the targets act from the next SYNC on,
  where each drive closes its position/velocity cascade on its own sensors), and
  ``tau_actual`` (N m per axis, updated in place: the torque the drives report applying since
  the last SYNC). A hardware with ``position_mode`` False takes torques only (its
  ``write_positions`` raises).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["BusReport", "Cause", "CauseKind", "Hardware", "NoBus"]

#: (what, node, count since the last report, total): one kind of frame that cannot be the
#: drives' (gimbal_rt.fieldbus), as ``Hardware.bus_report`` lists them.
BusReport = tuple[str, int | None, int, int]


class CauseKind(enum.Enum):
    """What stopped the gimbal: the kinds a status, an event and a test read without parsing."""

    BUS_SEND = "bus_send"            # the bus refused a frame (interface down, buffer full)
    EMCY = "emcy"                    # a drive's emergency message (``code``: its error code)
    BOOT_UP = "boot_up"              # a drive restarted (boot-up heartbeat seen)
    LEFT_ENABLED = "left_enabled"    # a drive left OPERATION ENABLED on its own
    ENABLE_FAILED = "enable_failed"  # the walk to OPERATION ENABLED did not end there
    TPDO_MISSING = "tpdo_missing"    # ``count`` TPDO1s missing in a row
    HEARTBEAT_LOST = "heartbeat_lost"  # no heartbeat within the consumer time
    LOOP_STALLED = "loop_stalled"    # the cycle itself skipped ``count`` cycles in a row
    LOOP_ERROR = "loop_error"        # an exception in the cycle
    OPERATOR = "operator"            # a stop asked for (command, signal)
    OTHER = "other"                  # anything else, said in ``text``


@dataclass(frozen=True, slots=True)
class Cause:
    """A stop's cause: its kind and node for programs, ``text`` (``str()``) for people."""

    kind: CauseKind
    text: str
    node: int | None = None  # the CANopen node, None when not one drive's
    code: int | None = None  # EMCY error code
    count: int | None = None  # frames or cycles, for TPDO_MISSING / LOOP_STALLED

    def __str__(self) -> str:
        return self.text

    def fields(self) -> dict[str, object]:
        """The cause as an event's / status' fields (``cause`` stays the text)."""
        out: dict[str, object] = {"cause": self.text, "cause_kind": self.kind.value}
        if self.node is not None:
            out["node"] = self.node
        if self.code is not None:
            out["code"] = self.code
        if self.count is not None:
            out["count"] = self.count
        return out


class Hardware(Protocol):
    #: Measured joint angles (rad) and rates (rad/s) of the last ``read``, updated in place.
    q_meas: list[float]
    qd_meas: list[float]
    #: Per axis: the measurement of the last ``read`` arrived (False: the stale value is kept);
    #: updated in place (the cycle keeps a reference to this list).
    fresh: list[bool]

    @property
    def torque_quantum(self) -> tuple[float, ...] | None:
        """Resolution (N m per axis) of the torques ``write`` can carry, None if exact."""

    @property
    def enabled(self) -> bool:
        """True while every drive is in OPERATION ENABLED (follows the torques written)."""

    def read(self, k: int) -> None:
        """SYNC ``k``: latch the sensors into ``q_meas`` / ``qd_meas`` (and ``fresh``)."""

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        """The torques (N m) computed in this cycle; they act from the next SYNC on."""

    def truth(self) -> tuple[float, ...] | None:
        """True (q1, q2, q3, qd1, qd2, qd3) at the last SYNC where the hardware is simulated,
        else None."""

    def health(self) -> Cause | None:
        """None while all is well, else the cause of a stop: its kind, node and a text naming
        both ("node 2: EMCY 0x4310 ...", "node 1: heartbeat lost", "node 3: 3 TPDO1 missing
        in a row"). Cheap: called every cycle (the same object while the cause stands)."""

    def quick_stop(self) -> None:
        """Request a CiA-402 quick stop on every axis, then disabled (non-blocking; carried by
        the next reads/writes)."""

    def enable(self) -> None:
        """Request fault reset, re-configuration of a drive that booted again, and the walk
        to OPERATION ENABLED (non-blocking; progresses with each read/write)."""

    def drive_states(self) -> tuple[str, ...]:
        """The CiA-402 state name per axis ("OPERATION ENABLED", "FAULT", ...)."""

    def close(self) -> None:
        """Release the hardware (zero torque, drives disabled where there are drives)."""

    def idle(self) -> None:
        """Between cycles (after the row, before the next wait): bounded, never waits."""

    def bus_counts(self) -> dict[str, object] | None:
        """Frames that could not be the drives', for the status; None without a bus."""

    def bus_report(self) -> list[BusReport]:
        """Those counted since the last call (the cycle asks once a second at most)."""

    @property
    def enable_error(self) -> str | None:
        """Why the last ``enable`` failed at once (re-configuring a drive), else None."""

    @property
    def disabled(self) -> bool:
        """Every drive's power stage off (the quick stop's ramps ended)."""

    @property
    def q_clean(self) -> Sequence[float] | None:
        """The fault-free joint angles (simulation only), else None."""

    @property
    def qd_clean(self) -> Sequence[float] | None:
        """The fault-free joint rates (simulation only), else None."""

    @property
    def position_mode(self) -> bool:
        """True: the drives' cascades take ``write_positions`` (CSP), not ``write``."""

    @property
    def tau_actual(self) -> Sequence[float]:
        """N m per axis the drives report applying (updated in place; position mode)."""

    def write_positions(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        """Position targets (rad, CSP) acting from the next SYNC on (``position_mode`` only)."""


class NoBus:
    """The Hardware members of a hardware without a bus (the model, a replayed log): nothing
    to book between cycles, no bus counters, nothing to report."""

    def idle(self) -> None:
        pass

    def bus_counts(self) -> dict[str, object] | None:
        return None

    def bus_report(self) -> list[BusReport]:
        return []
