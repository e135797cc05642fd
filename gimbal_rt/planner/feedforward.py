"""Torque feed-forward from the reference through the full model (thesis Eq 2.4 inverted).

Owns tau_ff = B(r) r_ddot + C(r, r_dot) r_dot + tau_f(r_dot) + g(r), evaluated at the planner's
reference, which the controller may add to its I-PD output. tau_f is the MODEL's friction: F_v
r_dot for the thesis' model (one viscous coefficient); for a parameter set with per-axis
friction (an identified model), per axis ``viscous r_dot + (coulomb + (static - coulomb)
exp(-(r_dot/stribeck_velocity)^2)) tanh(r_dot / v_eps)``: the sign smoothed over a small
velocity band ``v_eps`` so that a reference at rest asks for no friction torque and one that
passes through zero gets no torque step to chatter on. Must not decide whether it is used
(that is the controller's configuration) nor which model it inverts (the caller's ``params``,
no default), and must not allocate on the cycle path:
:class:`FeedForward` evaluates the model's generated scalar code into a preallocated array.

Why the model torque alone does not remove the lag (on Table 4.2 the pointing error is the
same with and without it: docs/benchmarks.md "Figures behind the code"): the I-PD law
u = k_q q + k_qd q_dot + k_xi xi (Eq 3.14) feeds back the measured state, not the error, so
along q = r its P and D terms still ask for k_q r + k_qd r_dot, which only the integrator can
supply, late. The controller therefore lets the reference into its P and D terms whenever it
is given this feed-forward (gimbal_rt.control.ipd, reference weighting), which makes q = r,
xi = 0 an equilibrium of the loop, and the lag goes. That part belongs to the controller,
which owns the gains and link 2's scheduling; this module only supplies the model torque.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import scalar as gen
from gimbal_rt.model.dynamics import coefficients
from gimbal_rt.model.params import GimbalParams

__all__ = ["FeedForward", "feedforward_torque", "V_EPS"]

#: rad/s, the band over which the feed-forward's Coulomb/Stribeck term changes sign: below the
#: plant family's largest Stribeck velocity (50 mrad/s) and one velocity-sensor count (15.7).
V_EPS = 0.01


class FeedForward:
    """tau_ff at a reference state; ``compute`` writes into ``out`` (3,) and allocates nothing
    beyond Python floats."""

    def __init__(self, params: GimbalParams, v_eps: float = V_EPS) -> None:
        """``params``: the controller's model, decided by the entry point (no default: a
        feed-forward on another gimbal than the gains and the observers would mix two)."""
        p = params
        if not (math.isfinite(v_eps) and v_eps > 0.0):
            raise ValueError(f"feed-forward v_eps: must be a finite number > 0 rad/s, got {v_eps}")
        self.params = p
        self._k = coefficients(p)
        self._fv = float(p.viscous)
        f = p.friction
        # per axis (viscous, coulomb, static - coulomb, 1 / stribeck_velocity); None: F_v I
        self._axes: tuple[tuple[float, float, float, float], ...] | None = None if f is None \
            else tuple((float(f.viscous[i]), float(f.coulomb[i]),
                        float(f.static[i] - f.coulomb[i]), 1.0 / float(f.stribeck_velocity[i]))
                       for i in range(3))
        self._inv_eps = 1.0 / v_eps

    def friction(self, w: float, axis: int) -> float:
        """The model's friction torque of ``axis`` (0..2) at reference velocity ``w``, N m."""
        ax = self._axes
        if ax is None:
            return self._fv * w
        fv, fc, ds, ivs = ax[axis]
        return fv * w + (fc + ds * math.exp(-(w * ivs) ** 2)) * math.tanh(w * self._inv_eps)

    def compute(self, q: NDArray[np.float64], qd: NDArray[np.float64],
                qdd: NDArray[np.float64], out: NDArray[np.float64]) -> None:
        """out = B(q) qdd + C(q, qd) qd + tau_f(qd) + g(q) (Eq 2.4), N m."""
        q1, q2, q3 = float(q[0]), float(q[1]), float(q[2])
        w1, w2, w3 = float(qd[0]), float(qd[1]), float(qd[2])
        a1, a2, a3 = float(qdd[0]), float(qdd[1]), float(qdd[2])
        k = self._k
        if self._axes is None:
            f1, f2, f3 = self._fv * w1, self._fv * w2, self._fv * w3
        else:
            f1, f2, f3 = self.friction(w1, 0), self.friction(w2, 1), self.friction(w3, 2)
        b11, b12, b13, b22, b23, b33 = gen.mass_matrix(q1, q2, q3, k)
        c11, c12, c13, c21, c22, c23, c31, c32, c33 = gen.coriolis_matrix(q1, q2, q3, w1, w2, w3, k)
        g1, g2, g3 = gen.gravity(q1, q2, q3, k)
        t1 = b11 * a1 + b12 * a2 + b13 * a3 + c11 * w1 + c12 * w2 + c13 * w3 + f1 + g1
        t2 = b12 * a1 + b22 * a2 + b23 * a3 + c21 * w1 + c22 * w2 + c23 * w3 + f2 + g2
        t3 = b13 * a1 + b23 * a2 + b33 * a3 + c31 * w1 + c32 * w2 + c33 * w3 + f3 + g3
        out[0] = t1
        out[1] = t2
        out[2] = t3


def feedforward_torque(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, params: GimbalParams,
                       out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """:meth:`FeedForward.compute`, allocating (not for the cycle path)."""
    res = out if out is not None else np.zeros(3)
    FeedForward(params).compute(np.asarray(q, dtype=float), np.asarray(qd, dtype=float),
                                np.asarray(qdd, dtype=float), res)
    return res
