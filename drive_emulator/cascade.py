"""The drive-internal position -> velocity -> torque PID cascade of mode CSP (industrial baseline).

Owns :class:`PidCascade` (one axis, one call per cycle, pure float math, no I/O, no clock) and
the factory tuning :func:`tune` / :func:`factory_gains`. The busless simulation reuses the
class for scenario mode "drive-pid", so the same numbers come out with and without the bus.

Structure (what servodrives such as the gimbal's EVEREST run, thesis section 1.1, with the
current loop taken as ideal: the torque command is the torque):
    v_ref = kp (q_ref - q) + kff (q_ref - q_ref_prev) / dt        position loop, P + feed-forward
    tau   = kv (v_ref - qd) + ki * integral(v_ref - qd) dt         velocity loop, PI
clipped to the torque limit, with conditional integration (the integrator holds while the
output is saturated in the direction of the error) against wind-up.

Tuning, for the same plant and the same specification as the thesis' LPV designs:
- velocity loop: PI by pole-zero cancellation on the link model J qdd = tau - f_v qd
  (J = 1 / b_i, Eq 3.4): ki / kv = f_v / J puts the PI zero on the mechanical pole, leaving a
  first-order loop of bandwidth w_v = kv / J; w_v = 100 rad/s for every axis, about 16 Hz,
  a tenth of the 1 kHz cycle (one cycle of delay costs 6 degrees of phase there) and low enough
  that the 1-count velocity quantum (0.016 rad/s) gives torque jitter under 2 % of the peak;
- position loop: kp = 4 / t_s with the settling times of the LPV designs (Appendix B:
  3.0, 2.0, 1.5 s): with w_v >> kp the loop is first order and settles (2 %) in t_s;
- velocity feed-forward kff = 1 (a CSP drive differentiates the cyclic target, standard
  practice); the drive knows no gravity model: its integrator takes link 2's gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["CascadeGains", "PidCascade", "tune", "factory_gains", "SETTLING_TIME",
           "VELOCITY_BANDWIDTH"]

SETTLING_TIME = (3.0, 2.0, 1.5)  # s, thesis Appendix B (alpha = 4 / t_s), per axis
VELOCITY_BANDWIDTH = 100.0  # rad/s


@dataclass(frozen=True)
class CascadeGains:
    """kp (1/s), kv (N m s/rad), ki (N m/rad), kff (0..1)."""

    kp: float
    kv: float
    ki: float
    kff: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "kv", "ki", "kff"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"cascade {name} must be a finite number >= 0, got {v!r}")
        if self.kff > 1.0:
            raise ValueError(f"cascade kff must be in [0, 1], got {self.kff}")


def tune(b: float, f_v: float, settling_time: float,
         velocity_bandwidth: float = VELOCITY_BANDWIDTH) -> CascadeGains:
    """Cascade gains for a link with input gain ``b`` (1/J) and viscous friction ``f_v``."""
    if not (b > 0.0 and f_v >= 0.0 and settling_time > 0.0 and velocity_bandwidth > 0.0):
        raise ValueError("tune needs b > 0, f_v >= 0, settling_time > 0, velocity_bandwidth > 0")
    j = 1.0 / b
    kv = velocity_bandwidth * j
    return CascadeGains(kp=4.0 / settling_time, kv=kv, ki=kv * f_v / j, kff=1.0)


def factory_gains(axis: int) -> CascadeGains:
    """The gains an axis' drive ships with, tuned on the shipped gimbal model (axis 1..3)."""
    if axis not in (1, 2, 3):
        raise ValueError(f"axis must be 1, 2 or 3, got {axis!r}")
    from gimbal_rt.model import control_model  # the model is the one place the physics lives

    cm = control_model()
    return tune(cm.b[axis - 1], cm.f_v, SETTLING_TIME[axis - 1])


class PidCascade:
    """One axis' cascade. ``step`` once per cycle; deterministic to the bit."""

    __slots__ = ("kp", "kv", "ki", "kff", "dt", "_integ", "_prev_ref", "_primed",
                 "saturated")

    def __init__(self, gains: CascadeGains, dt: float) -> None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"cascade dt must be > 0, got {dt!r}")
        self.dt = float(dt)
        self.kp = self.kv = self.ki = self.kff = 0.0
        self.set_gains(gains)
        self._integ = 0.0
        self._prev_ref = 0.0
        self._primed = False
        self.saturated = False

    def set_gains(self, gains: CascadeGains) -> None:
        self.kp, self.kv, self.ki, self.kff = (float(gains.kp), float(gains.kv),
                                               float(gains.ki), float(gains.kff))

    @property
    def gains(self) -> CascadeGains:
        return CascadeGains(self.kp, self.kv, self.ki, self.kff)

    def reset(self) -> None:
        """Forget the integrator and the previous target (bumpless start on the next step)."""
        self._integ = 0.0
        self._primed = False
        self.saturated = False

    def step(self, q_ref: float, q: float, qd: float, torque_limit: float) -> float:
        """Torque (N m) for target ``q_ref`` (rad) at measured ``q`` (rad), ``qd`` (rad/s)."""
        if not self._primed:
            self._prev_ref = q_ref
            self._primed = True
        v_ref = self.kp * (q_ref - q) + self.kff * (q_ref - self._prev_ref) / self.dt
        self._prev_ref = q_ref
        e = v_ref - qd
        integ = self._integ + self.ki * self.dt * e
        u = self.kv * e + integ
        if u > torque_limit:
            self.saturated = True
            if e <= 0.0:
                self._integ = integ
            return torque_limit
        if u < -torque_limit:
            self.saturated = True
            if e >= 0.0:
                self._integ = integ
            return -torque_limit
        self.saturated = False
        self._integ = integ
        return u
