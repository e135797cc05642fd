"""LPV I-PD controllers of the three links (thesis Eq 3.13-3.14, Fig 3.7, Eq 3.23-3.24).

Owns the control law of one 1 kHz cycle: per link ``u = k_q q + k_qd qd + k_xi xi`` with
``xi_dot = q - r`` (the reference enters only through the integral; the derivative term is the
velocity measurement, Fig 3.7), link 2's gain scheduled every cycle on theta_2(q2) in its two
hybrid regions, a torque limit per axis with anti-windup, and bumpless region changes. Pure: no
I/O, no clock, no allocation in :meth:`LpvIpd.step` (Python floats and one preallocated output
array), bit-for-bit deterministic. Must not estimate states or faults (see gimbal_rt.ftc) and
must not solve LMIs (gains come from gimbal_rt.synthesis.gains).

Additions to the thesis (it has no torque limit):
- anti-windup by conditional integration: while an axis is saturated, its integrator only
  integrates in the direction that brings the torque back inside the limit;
- bumpless region change: when q2 changes sign the gains jump (K of neg.theta_max to K of
  pos.theta_min); the integrator is re-set in that cycle so that the unsaturated torque is the
  one the previous gains gave at the same state, so the gearbox never sees a torque step;
- hysteresis on the region change (default 1 mm rad), so sensor noise around q2 = 0 cannot make
  the region chatter; inside the band the gain of the region kept is its vertex gain at the
  clamp |q2| = 0.1, exactly what Appendix B.2 gives for any |q2| < 0.1.
- bumpless start: :meth:`LpvIpd.reset` sets the integrators so that the first torque is a given
  one (the model's link-2 gravity torque by default), not the jump ``k_q q0`` would cause.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.synthesis.gains import ControllerGains

__all__ = ["IpdConfig", "LpvIpd", "FHA_MAX_TORQUE_NM"]

FHA_MAX_TORQUE_NM = 8.3  # Harmonic Drive FHA-11C-50 maximum torque (datasheet)


@dataclass(frozen=True)
class IpdConfig:
    """Configuration of the I-PD loop (validated)."""

    torque_limit: tuple[float, float, float] = (FHA_MAX_TORQUE_NM,) * 3  # N m per axis
    dt: float = 1e-3  # s, integrator step (one cycle)
    bumpless: bool = True  # re-set link 2's integrator when its hybrid region changes
    region_hysteresis: float = 1e-3  # rad: q2 must pass -h / +h to change region
    anti_windup: bool = True

    def __post_init__(self) -> None:
        lim = tuple(self.torque_limit)
        if len(lim) != 3:
            raise ValueError(f"controller.torque_limit: expected 3 values, got {len(lim)}")
        for i, v in enumerate(lim):
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0.0):
                raise ValueError(f"controller.torque_limit[{i}]: expected a number > 0 N m, "
                                 f"got {v!r}")
        object.__setattr__(self, "torque_limit", tuple(float(v) for v in lim))
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"controller.dt: expected > 0 s, got {self.dt}")
        if not (math.isfinite(self.region_hysteresis) and 0.0 <= self.region_hysteresis < 0.1):
            raise ValueError("controller.region_hysteresis: expected a value in [0, 0.1) rad, "
                             f"got {self.region_hysteresis}")


class LpvIpd:
    """The three I-PD loops. ``step(q, qd, r)`` returns the torque array (owned, overwritten).

    State: the integrators ``xi`` (rad s), link 2's region, the last saturation flags.
    """

    __slots__ = ("gains", "config", "tau", "xi1", "xi2", "xi3", "region", "saturated",
                 "_k1", "_k3", "_lim", "_dt", "_bumpless", "_hyst", "_aw", "_c", "_th2",
                 "_neg", "_pos", "_k2", "switches")

    def __init__(self, gains: ControllerGains, config: IpdConfig | None = None) -> None:
        self.gains = gains
        self.config = config if config is not None else IpdConfig()
        c = self.config
        self._k1 = tuple(float(x) for x in gains.k1)
        self._k3 = tuple(float(x) for x in gains.k3)
        for name, k in (("k1", self._k1), ("k3", self._k3)):
            if not k[2] < 0.0:
                raise ValueError(f"gains.{name}: the integral gain must be negative "
                                 f"(K = [-kp, -kd, -ki], Eq 3.14), got {k[2]}")
        for r, name in ((gains.neg, "neg"), (gains.pos, "pos")):
            if not (float(r.k_min[2]) < 0.0 and float(r.k_max[2]) < 0.0):
                raise ValueError(f"gains.link2.{name}: integral gains must be negative")
        self._neg = (gains.neg.theta_min, gains.neg.theta_max,
                     *map(float, gains.neg.k_min), *map(float, gains.neg.k_max))
        self._pos = (gains.pos.theta_min, gains.pos.theta_max,
                     *map(float, gains.pos.k_min), *map(float, gains.pos.k_max))
        self._c = float(gains.q2_clamp)
        self._th2 = gains.theta2
        self._lim = c.torque_limit
        self._dt = c.dt
        self._bumpless = c.bumpless
        self._hyst = c.region_hysteresis
        self._aw = c.anti_windup
        self.tau: NDArray[np.float64] = np.zeros(3)
        self.saturated = [False, False, False]
        self.switches = 0  # number of link-2 region changes since reset
        self.xi1 = self.xi2 = self.xi3 = 0.0
        self.region = 1
        self._k2 = (0.0, 0.0, -1.0)
        self.reset((0.0, 0.0, 0.0))

    def k2_gains(self, q2: float, region: int) -> tuple[float, float, float]:
        """Link-2 gain K(q2) = K_min (1 - h) + K_max h of ``region`` (-1 or +1), Eq 3.23-3.24.

        Appendix B.2 with the region given instead of taken from sign(q2): |q2| is clamped to
        >= q2_clamp with the region's sign, so a q2 of the other sign (inside the hysteresis
        band) gives the region's vertex gain at the clamp; h is clamped to [0, 1].
        """
        c = self._c
        if region < 0:
            r = self._neg
            qc = q2 if q2 < -c else -c
        else:
            r = self._pos
            qc = q2 if q2 > c else c
        h = (self._th2(qc) - r[0]) / (r[1] - r[0])
        if h < 0.0:
            h = 0.0
        elif h > 1.0:
            h = 1.0
        g = 1.0 - h
        return (r[2] * g + r[5] * h, r[3] * g + r[6] * h, r[4] * g + r[7] * h)

    def reset(self, q0: Sequence[float], qd0: Sequence[float] = (0.0, 0.0, 0.0),
              u0: Sequence[float] = (0.0, 0.0, 0.0), w: float = 0.0) -> None:
        """Start at state (q0, qd0) with the integrators set so the first torque is ``u0``;
        ``w``: the reference weighting of that first :meth:`step` (its reference at q0, rest):
        1 for trajectory tracking, whose P term then starts at zero."""
        q1, q2, q3 = (float(x) for x in q0)
        v1, v2, v3 = (float(x) for x in qd0)
        q1, q2p, q3 = q1 - w * q1, q2 - w * q2, q3 - w * q3  # the P terms' q - w r
        self.region = -1 if q2 < 0.0 else 1
        self._k2 = k2 = self.k2_gains(q2, self.region)
        k1, k3 = self._k1, self._k3
        self.xi1 = (float(u0[0]) - k1[0] * q1 - k1[1] * v1) / k1[2]
        self.xi2 = (float(u0[1]) - k2[0] * q2p - k2[1] * v2) / k2[2]
        self.xi3 = (float(u0[2]) - k3[0] * q3 - k3[1] * v3) / k3[2]
        self.tau[:] = 0.0
        self.saturated = [False, False, False]
        self.switches = 0

    def _limit(self, i: int, u: float, e: float, ki: float, xi: float) -> float:
        """Axis ``i``'s torque ``u`` limited to its +-limit into ``tau[i]`` (``saturated[i]``
        says whether it was); returns the integrator ``xi`` after this cycle's step ``e * dt``,
        by conditional integration: while saturated, only a step that brings the torque
        (``ki * xi`` is its integral part) back inside the limit is taken."""
        m = self._lim[i]
        if u > m:
            self.saturated[i] = True
            if not (self._aw and ki * e > 0.0):
                xi += e * self._dt
            u = m
        elif u < -m:
            self.saturated[i] = True
            if not (self._aw and ki * e < 0.0):
                xi += e * self._dt
            u = -m
        else:
            self.saturated[i] = False
            xi += e * self._dt
        self.tau[i] = u
        return xi

    def step(self, q1: float, q2: float, q3: float, v1: float, v2: float, v3: float,
             r1: float, r2: float, r3: float, f1: float = 0.0, f2: float = 0.0,
             f3: float = 0.0, w: float = 0.0, rv1: float = 0.0, rv2: float = 0.0,
             rv3: float = 0.0) -> NDArray[np.float64]:
        """One cycle: torques from positions q, velocities v (rad, rad/s) and references r.

        ``f1..f3``: torque feed-forward (N m) added before the limit (the integrators see the
        saturated sum, so anti-windup covers it too). ``w``, ``rv1..rv3``: reference weighting
        for trajectory tracking: the P and D terms act on ``q - w r`` and ``v - rv``; the
        defaults (0) are the thesis' I-PD, where the reference enters only through the
        integral (bit for bit: ``q - 0.0 * r`` is ``q``).

        Link 2 is scheduled on the q2 given here (the measurement, or the fault-free estimate
        when FTC closes the loop). Returns ``self.tau`` (N m), saturated to the limits.
        """
        # Link 1: robust K (Eq 3.15-3.17).
        k = self._k1
        xi = self.xi1
        e = q1 - r1
        p = q1 - w * r1
        d = v1 - rv1
        u = k[0] * p + k[1] * d + k[2] * xi + f1
        self.xi1 = self._limit(0, u, e, k[2], xi)

        # Link 2: hybrid LPV (Eq 3.18-3.24), region by sign(q2) with hysteresis.
        region = self.region
        h = self._hyst
        if region > 0:
            if q2 < -h:
                region = -1
        elif q2 >= h:
            region = 1
        k = self.k2_gains(q2, region)
        xi = self.xi2
        p = q2 - w * r2
        d = v2 - rv2
        if region != self.region:
            self.switches += 1
            if self._bumpless:
                kp = self._k2
                # Same unsaturated torque with the new gains as with the previous ones.
                xi = (kp[0] * p + kp[1] * d + kp[2] * xi - k[0] * p - k[1] * d) / k[2]
            self.region = region
        self._k2 = k
        u = k[0] * p + k[1] * d + k[2] * xi + f2
        e = q2 - r2
        self.xi2 = self._limit(1, u, e, k[2], xi)

        # Link 3: LTI (Eq 3.25-3.27).
        k = self._k3
        xi = self.xi3
        e = q3 - r3
        p = q3 - w * r3
        d = v3 - rv3
        u = k[0] * p + k[1] * d + k[2] * xi + f3
        self.xi3 = self._limit(2, u, e, k[2], xi)
        return self.tau
