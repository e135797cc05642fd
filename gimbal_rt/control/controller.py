"""The controller the 1 kHz cycle calls: FTC (optional) + LPV I-PD, one step per SYNC.

Owns :class:`GimbalController`: ``step(q_meas, qd_meas, q_ref) -> tau`` with modes
- ``"lpv"``: the I-PD loops on the raw sensors (thesis ch. 3);
- ``"lpv-ftc"``: the final FTC scheme of Fig 5.15 in front of them (the loop closes on the
  fault-free position estimate and the virtual velocity sensor).
It also remembers the torques it has commanded, because the observers need the torque that
acted over the last period: with the fieldbus timing of docs/design.md (tau_k computed from the
sensors of SYNC k takes effect at SYNC k + delay), that is tau_{k-1-delay}. Pure: no I/O, no
clock, no allocation per step, deterministic to the bit. Must not read sensors or talk to a bus.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.control.ipd import IpdConfig, LpvIpd
from gimbal_rt.ftc.pipeline import FtcConfig, FtcPipeline
from gimbal_rt.model.params import GimbalParams
from gimbal_rt.synthesis.gains import Gains

__all__ = ["GimbalController", "ControllerConfig", "CONTROLLER_MODES"]

CONTROLLER_MODES = ("lpv", "lpv-ftc")

Vec = Sequence[float] | NDArray[np.float64]


@dataclass(frozen=True)
class ControllerConfig:
    """What the cycle's controller does (validated)."""

    mode: str = "lpv-ftc"
    ipd: IpdConfig = IpdConfig()
    ftc: FtcConfig = FtcConfig()
    # Run the FTC but close the loop on the fault-free sensors it is NOT given (thesis Table
    # 5.1's "open-loop" estimation test); only with mode "lpv-ftc".
    ftc_open_loop: bool = False
    delay_cycles: int | None = None  # None: the gains' design value (spec.delay_cycles)

    def __post_init__(self) -> None:
        if self.mode not in CONTROLLER_MODES:
            raise ValueError(f"controller.mode: expected one of {', '.join(CONTROLLER_MODES)}, "
                             f"got {self.mode!r}")
        if self.ftc_open_loop and self.mode != "lpv-ftc":
            raise ValueError("ftc.open_loop: needs controller.mode = \"lpv-ftc\"")
        d = self.delay_cycles
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 10):
            raise ValueError(f"controller.delay_cycles: expected an integer in [0, 10], got {d!r}")


class GimbalController:
    """LPV I-PD of the three links, with the FTC pipeline in ``lpv-ftc`` mode.

    After :meth:`step`: ``tau`` (the returned array), ``q_used``/``v_used`` (what the I-PD saw),
    and, with FTC, ``ftc`` (q_hat, qd_hat and the six (gamma, offset) estimates per axis).
    """

    def __init__(self, gains: Gains, config: ControllerConfig | None = None, *,
                 params: GimbalParams) -> None:
        from gimbal_rt.model import control_model

        self.gains = gains
        self.config = c = config if config is not None else ControllerConfig()
        self.ipd = LpvIpd(gains.controller, c.ipd)
        self.tau: NDArray[np.float64] = self.ipd.tau
        self.delay = int(gains.spec.delay_cycles if c.delay_cycles is None else c.delay_cycles)
        cm = control_model(params)  # the controller's model: the hold torque and the FTC's
        self._g2c, self._g2s = cm.gravity_cos, cm.gravity_sin
        self.ftc: FtcPipeline | None = None
        if c.mode == "lpv-ftc":
            self.ftc = FtcPipeline(gains.observer, c.ftc, params=params)
        self._open = c.ftc_open_loop
        self._hist = [0.0] * (3 * (self.delay + 1))
        self._ptr = 0
        self.q_used = [0.0, 0.0, 0.0]
        self.v_used = [0.0, 0.0, 0.0]
        self.k = 0
        self._quantum: tuple[float, float, float] | None = None

    def set_torque_quantum(self, quantum: Sequence[float] | None) -> None:
        """Round every torque to these steps (N m per axis; None: exact), the resolution of
        the fieldbus' target torque (0x6071 in per mille of 0x6076), so that the torque the
        FTC's observers are told is the torque the drives apply. Without it the 8.3 mN m
        quantum is an unexplained input: on the Table 4.2 path it raised link 2's residual
        over the gate with no fault at all (2290 estimator updates, 0.17 deg RMS)."""
        if quantum is None:
            self._quantum = None
            return
        q = tuple(float(x) for x in quantum)
        if len(q) != 3 or not all(x > 0.0 and math.isfinite(x) for x in q):
            raise ValueError(f"torque quantum: expected 3 positive numbers (N m), got {quantum!r}")
        self._quantum = (q[0], q[1], q[2])

    def hold_torque(self, q: Sequence[float]) -> tuple[float, float, float]:
        """The model's gravity torque at q (link 2 only: link 1 turns about gravity and link 3's
        centre of mass is on its axis), the torque a bumpless start begins with."""
        q2 = float(q[1])
        return (0.0, self._g2c * math.cos(q2) + self._g2s * math.sin(q2), 0.0)

    def reset(self, q0: Sequence[float], qd0: Sequence[float] = (0.0, 0.0, 0.0),
              hold: bool = True) -> None:
        """Start at (q0, qd0), no history, integrators set so the first torque holds the
        gravity torque; ``hold=False`` when a torque feed-forward supplies that hold (it
        would otherwise be asked for twice)."""
        self.ipd.reset(q0, qd0, self.hold_torque(q0) if hold else (0.0, 0.0, 0.0))
        if self.ftc is not None:
            self.ftc.reset()
        self._hist[:] = [0.0] * len(self._hist)
        self._ptr = 0
        self.k = 0

    def step(self, q_meas: Vec, qd_meas: Vec, q_ref: Vec, tau_ff: Vec | None = None,
             q_clean: Vec | None = None, qd_clean: Vec | None = None,
             qd_ref: Vec | None = None) -> NDArray[np.float64]:
        """One cycle: torques (N m) from the sensors of SYNC k and the reference.

        ``tau_ff`` (with ``qd_ref``): trajectory tracking for a smooth reference: the model
        torque of the reference is added and the reference also enters the P and D terms
        (otherwise they would oppose the feed-forward: I-PD acts on q, not on q - r).
        ``q_clean`` / ``qd_clean``: the fault-free sensors, used only with ``ftc_open_loop``.
        """
        h = self._hist
        p = self._ptr
        q1, q2, q3 = float(q_meas[0]), float(q_meas[1]), float(q_meas[2])
        v1, v2, v3 = float(qd_meas[0]), float(qd_meas[1]), float(qd_meas[2])
        ftc = self.ftc
        if ftc is not None:
            # Torque over [t_{k-1}, t_k]: the oldest entry of the history.
            ftc.step(q1, q2, q3, v1, v2, v3, h[3 * p], h[3 * p + 1], h[3 * p + 2])
            if self._open:
                if q_clean is None or qd_clean is None:
                    raise ValueError("ftc_open_loop: step() needs q_clean and qd_clean")
                q1, q2, q3 = float(q_clean[0]), float(q_clean[1]), float(q_clean[2])
                v1, v2, v3 = float(qd_clean[0]), float(qd_clean[1]), float(qd_clean[2])
            else:
                a1, a2, a3 = ftc.axes
                q1, q2, q3 = a1.q_ctrl, a2.q_ctrl, a3.q_ctrl
                v1, v2, v3 = a1.v_ctrl, a2.v_ctrl, a3.v_ctrl
        qu, vu = self.q_used, self.v_used
        qu[0] = q1
        qu[1] = q2
        qu[2] = q3
        vu[0] = v1
        vu[1] = v2
        vu[2] = v3
        r1, r2, r3 = float(q_ref[0]), float(q_ref[1]), float(q_ref[2])
        if tau_ff is None:
            tau = self.ipd.step(q1, q2, q3, v1, v2, v3, r1, r2, r3)
        elif qd_ref is None:
            tau = self.ipd.step(q1, q2, q3, v1, v2, v3, r1, r2, r3,
                                float(tau_ff[0]), float(tau_ff[1]), float(tau_ff[2]))
        else:
            tau = self.ipd.step(q1, q2, q3, v1, v2, v3, r1, r2, r3,
                                float(tau_ff[0]), float(tau_ff[1]), float(tau_ff[2]), 1.0,
                                float(qd_ref[0]), float(qd_ref[1]), float(qd_ref[2]))
        qz = self._quantum
        if qz is not None:
            # What the drives will really apply (the bus carries whole torque quanta): the
            # observers must be told that torque, not the float behind it.
            tau[0] = round(tau[0] / qz[0]) * qz[0]
            tau[1] = round(tau[1] / qz[1]) * qz[1]
            tau[2] = round(tau[2] / qz[2]) * qz[2]
        h[3 * p] = float(tau[0])
        h[3 * p + 1] = float(tau[1])
        h[3 * p + 2] = float(tau[2])
        self._ptr = (p + 1) % (self.delay + 1)
        self.k += 1
        return tau
