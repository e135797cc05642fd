"""Torque feed-forward from the reference through the full model (thesis Eq 2.4 inverted).

Owns tau_ff = B(r) r_ddot + C(r, r_dot) r_dot + F_v r_dot + g(r), evaluated at the planner's
reference, which the controller may add to its I-PD output. Must not decide whether it is used
(that is the controller's configuration) and must not allocate on the cycle path:
:class:`FeedForward` evaluates the model's generated scalar code into a preallocated array.

Why the model torque alone does not remove the lag (measured, Table 4.2 run: RMS pointing error
8.11 deg without, 8.13 deg with): the I-PD law u = k_q q + k_qd q_dot + k_xi xi (Eq 3.14) feeds
back the measured state, not the error, so along q = r its P and D terms still ask for
k_q r + k_qd r_dot, which only the integrator can supply, late. The controller therefore lets
the reference into its P and D terms whenever it is given this feed-forward
(gimbal_rt.control.ipd, reference weighting), which makes q = r, xi = 0 an equilibrium of the
loop: the same run then gives 0.015 deg. That part belongs to the controller, which owns the
gains and link 2's scheduling; this module only supplies the model torque.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import _generated as gen
from gimbal_rt.model.dynamics import coefficients
from gimbal_rt.model.params import GimbalParams, default_params

__all__ = ["FeedForward", "feedforward_torque"]


class FeedForward:
    """tau_ff at a reference state; ``compute`` writes into ``out`` (3,) and allocates nothing
    beyond Python floats."""

    def __init__(self, params: GimbalParams | None = None) -> None:
        p = params if params is not None else default_params()
        self.params = p
        self._k = coefficients(p)
        self._fv = float(p.viscous)

    def compute(self, q: NDArray[np.float64], qd: NDArray[np.float64],
                qdd: NDArray[np.float64], out: NDArray[np.float64]) -> None:
        """out = B(q) qdd + C(q, qd) qd + F_v qd + g(q) (Eq 2.4), N m."""
        q1, q2, q3 = float(q[0]), float(q[1]), float(q[2])
        w1, w2, w3 = float(qd[0]), float(qd[1]), float(qd[2])
        a1, a2, a3 = float(qdd[0]), float(qdd[1]), float(qdd[2])
        k = self._k
        fv = self._fv
        b11, b12, b13, b22, b23, b33 = gen.mass_matrix(q1, q2, q3, k)
        c11, c12, c13, c21, c22, c23, c31, c32, c33 = gen.coriolis_matrix(q1, q2, q3, w1, w2, w3, k)
        g1, g2, g3 = gen.gravity(q1, q2, q3, k)
        t1 = b11 * a1 + b12 * a2 + b13 * a3 + c11 * w1 + c12 * w2 + c13 * w3 + fv * w1 + g1
        t2 = b12 * a1 + b22 * a2 + b23 * a3 + c21 * w1 + c22 * w2 + c23 * w3 + fv * w2 + g2
        t3 = b13 * a1 + b23 * a2 + b33 * a3 + c31 * w1 + c32 * w2 + c33 * w3 + fv * w3 + g3
        out[0] = t1
        out[1] = t2
        out[2] = t3


def feedforward_torque(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike,
                       params: GimbalParams | None = None,
                       out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """:meth:`FeedForward.compute`, allocating (not for the cycle path)."""
    res = out if out is not None else np.zeros(3)
    FeedForward(params).compute(np.asarray(q, dtype=float), np.asarray(qd, dtype=float),
                                np.asarray(qdd, dtype=float), res)
    return res
