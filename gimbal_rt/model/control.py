"""The control-oriented model and its LPV embedding (thesis 3.1-3.2).

Owns the decoupled model (Eq 3.1: only the diagonals of B and C), the constant input gains
b = mean diag(B~^-1) (Eq 3.4), the embedded parameters theta_1 (Eq 3.8), theta_2 (Eq 3.10),
theta_3 (Eq 3.11) and link 3's constant (Eq 3.12), and their bounds over the working region
q in [-pi, pi]^3, qd in [-2 pi, 2 pi]^3 (Tables 3.1, 3.2). Everything is computed from the full
model of ``dynamics.py``, nothing is copied from the thesis. Must not design controllers.

How the bounds are found (a search that can be trusted, not a local optimiser's luck):
- theta_1 and theta_3 are affine in qd (C is linear in qd), so over the qd box their extremes
  are at the box's vertices: max = const + 2 pi sum_k |c_iik(q)|. What remains is a smooth
  periodic function of (q2, q3) (B does not depend on q1: joint 1 turns about gravity). It is
  maximised on a dense periodic grid and the best grid points are polished by a bounded local
  search (model.linalg.maximise_box); the grid spacing bounds what can be missed.
- theta_2 is a function of q2 alone for this gimbal (link 3's centre of mass lies on its axis;
  checked at construction): a dense 1-D grid on each side of the partition plus polishing.
- The means of Eq 3.4 are integrals of smooth periodic functions over the torus, for which the
  uniform grid (trapezoid rule) converges exponentially; 64 points per axis is exact to ~1e-12.

Where the thesis is wrong: Eq 3.8 prints the constant qd2 term of theta_1 as 0.00694; it is
0.000694. theta_1 = -b1 (f_v + 1/2 dB11/dq2 qd2 + ...), and the derivative of a periodic function
has zero mean over q2: -0.0013887 cos^2 q2 + 0.000694 has, + 0.00694 has not (our theta_1 matches
the corrected expression to 1e-6, tests/test_model_control.py). b2 = 52.5 in the thesis is the
exact mean 52.63 rounded; its theta_2 coefficients (Eq 3.10) are 52.5 g2, which ours reproduce to
four figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from gimbal_rt.model import _generated as gen
from gimbal_rt.model.dynamics import coefficients
from gimbal_rt.model.linalg import maximise_box
from gimbal_rt.model.params import GimbalParams, default_params

__all__ = ["ControlModel", "control_model", "theta1", "theta2_raw", "theta3", "decoupled_dynamics",
           "simplified_dynamics"]

WORK_Q = math.pi  # |q_i| <= pi
WORK_QD = 2.0 * math.pi  # |qd_i| <= 2 pi
Q2_CLAMP = 0.1  # partition of q2 (Eq 3.10, Appendix B.2)


def _christoffel_diag(i: int, q2: float, q3: float, k: tuple[float, ...]) -> tuple[float, ...]:
    """c_iik(q) for k = 1..3: the coefficients of qd_k in C_ii (read off the generated C)."""
    out = []
    for j in range(3):
        qd = [0.0, 0.0, 0.0]
        qd[j] = 1.0
        out.append(gen.coriolis_matrix(0.0, q2, q3, *qd, k)[4 * i])
    return tuple(out)


def theta1(q: np.ndarray, qd: np.ndarray, params: GimbalParams | None = None,
           b1: float | None = None) -> float:
    """theta_1(q, qd) = -b1 (c11(q, qd) + f_v), link 1's embedded parameter (Eq 3.7-3.8)."""
    p = params if params is not None else default_params()
    k = coefficients(p)
    b = b1 if b1 is not None else control_model(p).b[0]
    c11 = gen.coriolis_matrix(*(float(x) for x in q), *(float(x) for x in qd), k)[0]
    return -b * (c11 + p.viscous)


def theta3(q: np.ndarray, qd: np.ndarray, params: GimbalParams | None = None) -> float:
    """theta_3(q, qd) = -b2 (c22(q, qd) + f_v), link 2's damping parameter (Eq 3.9, 3.11)."""
    p = params if params is not None else default_params()
    b2 = control_model(p).b[1]
    c22 = gen.coriolis_matrix(*(float(x) for x in q), *(float(x) for x in qd), coefficients(p))[4]
    return -b2 * (c22 + p.viscous)


def theta2_raw(q2: float, params: GimbalParams | None = None, b2: float | None = None) -> float:
    """theta_2(q) = -b2 g2(q) / q2 without the clamp (Eq 3.10); undefined at q2 = 0."""
    p = params if params is not None else default_params()
    b = b2 if b2 is not None else control_model(p).b[1]
    return -b * gen.gravity(0.0, q2, 0.0, coefficients(p))[1] / q2


@dataclass(frozen=True)
class ControlModel:
    """Per-link LPV plants x = [q_i, qd_i], xdot = [[0, 1], [theta_a, theta_b]] x + [0, b_i] tau_i.

    link 1: theta_a = 0, theta_b = theta_1 in [theta1_min, theta1_max];
    link 2: theta_a = theta_2 in theta2_neg (q2 <= -0.1) or theta2_pos (q2 >= 0.1),
    theta_b = theta3;
    link 3: theta_a = 0, theta_b = theta_link3 (LTI).
    """

    b: tuple[float, float, float]
    f_v: float
    theta1_min: float
    theta1_max: float
    theta2_neg: tuple[float, float]
    theta2_pos: tuple[float, float]
    theta3: float  # the constant the design uses: -b2 f_v (the Coriolis part is neglected)
    theta3_range: tuple[float, float]  # what theta_3 really spans over the working region
    theta_link3: float
    gravity_cos: float  # g2(q2) = gravity_cos cos q2 + gravity_sin sin q2 (N m)
    gravity_sin: float
    params_hash: str
    q2_clamp: float = Q2_CLAMP

    @property
    def theta1_mid(self) -> float:
        """Midpoint of theta_1's range, the observer's A of link 1 (Eq 5.18)."""
        return 0.5 * (self.theta1_min + self.theta1_max)

    def gravity_accel2(self, q2: float) -> float:
        """-b2 g2(q2): link 2's gravity as an acceleration (rad/s^2), theta_2 q2 without clamp."""
        return -self.b[1] * (self.gravity_cos * math.cos(q2) + self.gravity_sin * math.sin(q2))

    def theta2(self, q2: float) -> float:
        """theta_2(q2) with |q2| clamped to >= 0.1 and sign kept (Eq 3.10, Appendix B.2).

        q2 = 0 exactly counts as the positive region, as Appendix B.2's ``sign`` fallback does
        (it uses the positive-region gain there).
        """
        c = self.q2_clamp
        if q2 >= 0.0:
            q2 = c if q2 < c else q2
        else:
            q2 = -c if q2 > -c else q2
        return self.gravity_accel2(q2) / q2

    def plant(self, link: int, theta_a: float, theta_b: float) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of link ``link`` (1..3) at the given embedded parameters (Eq 3.6)."""
        a = np.array([[0.0, 1.0], [theta_a, theta_b]])
        return a, np.array([[0.0], [self.b[link - 1]]])

    def vertices(self, link: int) -> list[tuple[float, float]]:
        """(theta_a, theta_b) at the polytope vertices used by the synthesis."""
        if link == 1:
            return [(0.0, self.theta1_min), (0.0, self.theta1_max)]
        if link == 2:
            return [(self.theta2_neg[0], self.theta3), (self.theta2_neg[1], self.theta3),
                    (self.theta2_pos[0], self.theta3), (self.theta2_pos[1], self.theta3)]
        if link == 3:
            return [(0.0, self.theta_link3)]
        raise ValueError(f"link must be 1, 2 or 3, got {link}")


def _grid_extreme(fun: object, lo: list[float], hi: list[float], n: int, sign: float) -> float:
    """sign * max over the box of sign * fun, by a dense grid then local polishing."""
    f = fun  # callable taking a 1-D array
    axes = [np.linspace(a, b, n) for a, b in zip(lo, hi, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)
    vals = np.array([sign * f(p) for p in pts])  # type: ignore[operator]
    best = float(vals.max())
    spacing = max((b - a) / (n - 1) for a, b in zip(lo, hi, strict=True))
    for idx in np.argsort(vals)[-5:]:
        _, val = maximise_box(lambda x: sign * f(x), pts[idx], lo, hi, spacing)  # type: ignore[operator]
        best = max(best, val)
    return sign * best


@lru_cache(maxsize=16)
def control_model(params: GimbalParams | None = None) -> ControlModel:
    """Build the control-oriented model of ``params`` (cached per parameter set)."""
    p = params if params is not None else default_params()
    k = coefficients(p)
    # Eq 3.4: b_i = mean over the working region of 1 / B_ii(q) (B does not depend on q1).
    n = 64
    grid = np.linspace(-math.pi, math.pi, n, endpoint=False)
    inv = np.zeros(3)
    for q2 in grid:
        for q3 in grid:
            b11, _, _, b22, _, b33 = gen.mass_matrix(0.0, float(q2), float(q3), k)
            inv += (1.0 / b11, 1.0 / b22, 1.0 / b33)
    b = inv / (n * n)
    b1, b2, b3 = float(b[0]), float(b[1]), float(b[2])
    fv = p.viscous

    # theta_1 = -b1 f_v - b1 sum_k c11k(q) qd_k: extremes at qd vertices (affine in qd).
    def spread1(x: np.ndarray) -> float:
        return sum(abs(c) for c in _christoffel_diag(0, float(x[0]), float(x[1]), k))

    s1 = _grid_extreme(spread1, [-WORK_Q, -WORK_Q], [WORK_Q, WORK_Q], 61, 1.0)
    def spread2(x: np.ndarray) -> float:
        return sum(abs(c) for c in _christoffel_diag(1, float(x[0]), float(x[1]), k))

    s3 = _grid_extreme(spread2, [-WORK_Q, -WORK_Q], [WORK_Q, WORK_Q], 61, 1.0)

    # Gravity of link 2: g2 = G_c cos q2 + G_s sin q2 when link 3's CoM is on its axis.
    gc = gen.gravity(0.0, 0.0, 0.0, k)[1]
    gs = gen.gravity(0.0, math.pi / 2, 0.0, k)[1]
    for q2 in np.linspace(-math.pi, math.pi, 13):
        for q3 in np.linspace(-math.pi, math.pi, 7):
            g2 = gen.gravity(0.3, float(q2), float(q3), k)[1]
            if abs(g2 - (gc * math.cos(q2) + gs * math.sin(q2))) > 1e-9 * (1.0 + abs(gc)):
                raise ValueError("link 2's gravity torque depends on q1 or q3 for these parameters "
                                 "(link 3's centre of mass is off its axis): the LPV embedding "
                                 "of Eq 3.10 does not hold")

    def th2(x: np.ndarray) -> float:
        q2 = float(x[0])
        return -b2 * (gc * math.cos(q2) + gs * math.sin(q2)) / q2

    neg = (_grid_extreme(th2, [-WORK_Q], [-Q2_CLAMP], 2001, -1.0),
           _grid_extreme(th2, [-WORK_Q], [-Q2_CLAMP], 2001, 1.0))
    pos = (_grid_extreme(th2, [Q2_CLAMP], [WORK_Q], 2001, -1.0),
           _grid_extreme(th2, [Q2_CLAMP], [WORK_Q], 2001, 1.0))
    th1c = -b1 * fv
    th3c = -b2 * fv
    # c33 = 1/2 dB33/dq3 = 0: link 3 is exactly linear in the decoupled model (Eq 3.12).
    c33 = max(abs(c) for c in _christoffel_diag(2, 0.7, -1.1, k))
    return ControlModel(
        b=(b1, b2, b3),
        f_v=fv,
        theta1_min=th1c - b1 * WORK_QD * s1,
        theta1_max=th1c + b1 * WORK_QD * s1,
        theta2_neg=neg,
        theta2_pos=pos,
        theta3=th3c,
        theta3_range=(th3c - b2 * WORK_QD * s3, th3c + b2 * WORK_QD * s3),
        theta_link3=-b3 * (fv + c33),
        gravity_cos=gc,
        gravity_sin=gs,
        params_hash=p.hash,
    )


def decoupled_dynamics(q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
                       params: GimbalParams | None = None) -> np.ndarray:
    """qdd of the decoupled model B~ qdd + C~ qd + F_v qd + g = tau (Eq 3.1-3.2)."""
    from gimbal_rt.model.dynamics import coriolis_matrix, gravity_torque, mass_matrix

    p = params if params is not None else default_params()
    bd = np.diag(mass_matrix(q, p))
    cd = np.diag(coriolis_matrix(q, qd, p))
    return (np.asarray(tau) - cd * qd - p.viscous * np.asarray(qd) - gravity_torque(q, p)) / bd


def simplified_dynamics(q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
                        params: GimbalParams | None = None) -> np.ndarray:
    """qdd of the simplified COM with constant B^-1 bar (Eq 3.4)."""
    from gimbal_rt.model.dynamics import coriolis_matrix, gravity_torque

    p = params if params is not None else default_params()
    cm = control_model(p)
    cd = np.diag(coriolis_matrix(q, qd, p))
    return np.array(cm.b) * (np.asarray(tau) - cd * qd - p.viscous * np.asarray(qd)
                             - gravity_torque(q, p))
