"""Luenberger observers of one link, discretised exactly (thesis Eq 5.19, 5.26, Section 5.3).

Owns the discrete-time observers the FTC pipeline runs at 1 kHz: the continuous observer
``xhat_dot = A xhat + B u [+ (0, a_g(y_q))] - L (y - C xhat)`` (gains and A from
gimbal_rt.synthesis.gains; ``a_g`` is link 2's gravity acceleration, a known input evaluated at
the observer's position input) for C = I (position path) and C = [1 0] (velocity path).
Must not estimate faults or compute control.

Discretisation (computed once, at construction, with model.linalg.expm: the service loads no
scipy): the observer is an LTI system ``xhat_dot = F xhat + B u + G w`` with F = A + L C and
exogenous inputs u (torque) and w = (a_g, y). Over one cycle [t_{k-1}, t_k]:
- u is held (zero-order hold): the drive applies one target torque from SYNC to SYNC, so ZOH is
  exact for it;
- w is linear between its samples at t_{k-1} and t_k (first-order hold, triangle hold): the
  sensors sample continuous signals, and the FOH removes the half-cycle lag a ZOH of y would add
  (with link 3's velocity gain of ~534 1/s that lag alone is a velocity error of 0.27 s x qdd).
Both are exact solutions of the ODE for such inputs (block matrix exponential of
[[F, B, G, 0], [0, 0, 0, 0], [0, 0, 0, I], [0, 0, 0, 0]] dt), so the fast mode of link 3
(-536 1/s, 0.54 of a cycle) is represented exactly where forward Euler (1 + dt F) would place it
at 0.46 instead of exp(-0.536) = 0.585 and change the observer's error dynamics.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.model.linalg import expm, observer_gain
from gimbal_rt.synthesis.gains import ObserverLink

__all__ = ["discretize_observer", "FullObserver", "PositionObserver", "DisturbanceObserver",
           "DiscreteMatrices",
           "gravity_function", "spectral_radius"]

FloatArray = NDArray[np.float64]

# (Phi (2x2), Gamma_u (2,), Gamma_w0 (2 x m), Gamma_w1 (2 x m)):
# x_k = Phi x_{k-1} + Gamma_u u + Gamma_w0 w_{k-1} + Gamma_w1 w_k
DiscreteMatrices = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


def discretize_observer(f: FloatArray, b: FloatArray, g: FloatArray, dt: float) -> DiscreteMatrices:
    """Exact discretisation of x' = F x + B u + G w, u by ZOH and w by FOH, over ``dt``."""
    f = np.asarray(f, dtype=float)
    b = np.asarray(b, dtype=float).reshape(-1, 1)
    g = np.asarray(g, dtype=float)
    n, m = f.shape[0], g.shape[1]
    size = n + 1 + 2 * m
    big = np.zeros((size, size))
    big[:n, :n] = f
    big[:n, n:n + 1] = b
    big[:n, n + 1:n + 1 + m] = g
    big[n + 1:n + 1 + m, n + 1 + m:] = np.eye(m)
    e = expm(big * dt)
    phi = e[:n, :n]
    gam_u = e[:n, n]
    gw0 = e[:n, n + 1:n + 1 + m]  # acts on w_{k-1}
    gw_slope = e[:n, n + 1 + m:]  # acts on (w_k - w_{k-1}) / dt
    return phi, gam_u, gw0 - gw_slope / dt, gw_slope / dt


def _continuous(link: ObserverLink, position_only: bool) -> tuple[FloatArray, FloatArray,
                                                                   FloatArray]:
    if link.model == "lpv-theta2":
        raise ValueError("observer model 'lpv-theta2' (A scheduled on theta_2, Eq 5.26) cannot be "
                         "discretised once; the default link-2 observer takes gravity as a known "
                         "input instead")
    a = np.asarray(link.a, dtype=float)
    c = np.array([[1.0, 0.0]]) if position_only else np.eye(2)
    lmat = (np.asarray(link.l_position, dtype=float).reshape(2, 1) if position_only
            else np.asarray(link.l_full, dtype=float))
    f = a + lmat @ c
    e_g = np.array([[0.0], [1.0 if link.gravity_input else 0.0]])
    g = np.hstack([e_g, -lmat])  # w = (a_g, y)
    return f, np.array([0.0, float(link.b)]), g



def _rows(matrices: tuple[np.ndarray, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The two rows of a discretised observer as floats for the scalar step: the state (q, v),
    the torque, then the (start, end of cycle) pair of every first-order-hold input."""
    phi, gu, w0, w1 = matrices

    def row(i: int) -> tuple[float, ...]:
        held = [x for j in range(w0.shape[1]) for x in (w0[i, j], w1[i, j])]
        return tuple(float(x) for x in (phi[i, 0], phi[i, 1], gu[i], *held))
    return row(0), row(1)

class FullObserver:
    """C = I observer (position path): inputs torque, virtual position and virtual velocity.

    :meth:`coast` advances the model alone (L = 0, same exact discretisation): what the FTC
    does for a moment when the position sensor has just jumped, so that the observer's memory
    of the fault-free position is not pulled by the faulty reading before the estimator has
    identified the fault (the "inertia" thesis 5.2 asks of the observer, made explicit).
    """

    __slots__ = ("q", "v", "_c", "_m", "_d", "dq", "dv", "gravity_input", "matrices",
                 "error_poles")

    def __init__(self, link: ObserverLink, dt: float = 1e-3) -> None:
        f, b, g = _continuous(link, position_only=False)
        self.matrices = discretize_observer(f, b, g, dt)
        self.error_poles = np.linalg.eigvals(f)
        # Row-wise float coefficients: x, v, u, g0, g1, yq0, yq1, yv0, yv1.
        self._c = _rows(self.matrices)
        a = np.asarray(link.a, dtype=float)
        e_g = np.array([[0.0], [1.0 if link.gravity_input else 0.0]])
        # The model alone (coast): x, v, u, g0, g1.
        self._m = _rows(discretize_observer(a, np.array([0.0, float(link.b)]), e_g, dt))
        # step() minus coast() from the same state and inputs: the correction the sensors
        # make in one cycle (linear in state, inputs and sensors), for step_tracked().
        self._d = tuple(tuple(self._c[i][j] - (self._m[i][j] if j < 5 else 0.0)
                              for j in range(9)) for i in range(2))
        self.dq = 0.0
        self.dv = 0.0
        self.gravity_input = bool(link.gravity_input)
        self.q = 0.0
        self.v = 0.0

    def reset(self, q: float, v: float) -> None:
        self.q = float(q)
        self.v = float(v)

    def step(self, u: float, g0: float, g1: float, yq0: float, yq1: float, yv0: float,
             yv1: float) -> None:
        """Advance over one cycle: torque u held, gravity accel g and sensors y from k-1 to k."""
        (a0, a1, a2, a3, a4, a5, a6, a7, a8), (b0, b1, b2, b3, b4, b5, b6, b7, b8) = self._c
        q, v = self.q, self.v
        self.q = (a0 * q + a1 * v + a2 * u + a3 * g0 + a4 * g1 + a5 * yq0 + a6 * yq1
                  + a7 * yv0 + a8 * yv1)
        self.v = (b0 * q + b1 * v + b2 * u + b3 * g0 + b4 * g1 + b5 * yq0 + b6 * yq1
                  + b7 * yv0 + b8 * yv1)

    def step_tracked(self, u: float, g0: float, g1: float, yq0: float, yq1: float, yv0: float,
                     yv1: float) -> None:
        """:meth:`step`, also leaving in ``dq``, ``dv`` how far the sensors moved the state
        this cycle compared with a :meth:`coast` (the model alone)."""
        (d0, d1, d2, d3, d4, d5, d6, d7, d8), (e0, e1, e2, e3, e4, e5, e6, e7, e8) = self._d
        q, v = self.q, self.v
        self.dq = (d0 * q + d1 * v + d2 * u + d3 * g0 + d4 * g1 + d5 * yq0 + d6 * yq1
                   + d7 * yv0 + d8 * yv1)
        self.dv = (e0 * q + e1 * v + e2 * u + e3 * g0 + e4 * g1 + e5 * yq0 + e6 * yq1
                   + e7 * yv0 + e8 * yv1)
        self.step(u, g0, g1, yq0, yq1, yv0, yv1)

    def coast(self, u: float, g0: float, g1: float) -> None:
        """Advance over one cycle on the model only (no sensor correction)."""
        (a0, a1, a2, a3, a4), (b0, b1, b2, b3, b4) = self._m
        q, v = self.q, self.v
        self.q = a0 * q + a1 * v + a2 * u + a3 * g0 + a4 * g1
        self.v = b0 * q + b1 * v + b2 * u + b3 * g0 + b4 * g1


class PositionObserver:
    """C = [1 0] observer (velocity path): inputs torque and a position (the fault-free q_hat)."""

    __slots__ = ("q", "v", "_c", "gravity_input", "matrices", "error_poles")

    def __init__(self, link: ObserverLink, dt: float = 1e-3) -> None:
        f, b, g = _continuous(link, position_only=True)
        self.matrices = discretize_observer(f, b, g, dt)
        self.error_poles = np.linalg.eigvals(f)
        # Row-wise float coefficients: x, v, u, g0, g1, y0, y1.
        self._c = _rows(self.matrices)
        self.gravity_input = bool(link.gravity_input)
        self.q = 0.0
        self.v = 0.0

    def reset(self, q: float, v: float) -> None:
        self.q = float(q)
        self.v = float(v)

    def step(self, u: float, g0: float, g1: float, y0: float, y1: float) -> None:
        (a0, a1, a2, a3, a4, a5, a6), (b0, b1, b2, b3, b4, b5, b6) = self._c
        q, v = self.q, self.v
        self.q = a0 * q + a1 * v + a2 * u + a3 * g0 + a4 * g1 + a5 * y0 + a6 * y1
        self.v = b0 * q + b1 * v + b2 * u + b3 * g0 + b4 * g1 + b5 * y0 + b6 * y1


def _disturbance_rows(a3: FloatArray, b3: FloatArray, e_g: FloatArray, lvec: FloatArray,
                      dt: float) -> tuple[tuple[float, ...], ...]:
    """Rows (q, v, tau, u, g0, g1, y0, y1) of x' = (A - L C) x + B u + e_g a_g + L y, C = [1 0 0],
    discretised exactly (u by ZOH, a_g and y by FOH)."""
    c = np.array([[1.0, 0.0, 0.0]])
    lm = lvec.reshape(3, 1)
    phi, gu, w0, w1 = discretize_observer(a3 - lm @ c, b3, np.hstack([e_g, lm]), dt)
    return tuple(tuple(float(x) for x in (phi[i, 0], phi[i, 1], phi[i, 2], gu[i], w0[i, 0],
                                          w1[i, 0], w0[i, 1], w1[i, 1])) for i in range(3))


class DisturbanceObserver:
    """Observer of (q, v, tau_d) from one position input, tau_d a torque the model lacks.

    The plant is not the model (docs/ftc.md): its inertia, friction and gravity differ, and the
    thesis' observers (velocity row of L ~ 0) turn that into q_hat errors of tenths of a radian.
    Here the model gets a disturbance torque state, tau_d' = 0, and two gain sets, chosen by the
    caller each cycle (``tracking``):
    - tracking (the sensors are trusted): L places the three error poles at ``poles`` (plant-
      independent, rad/s): tau_d absorbs the model's error, q_hat follows the sensor closely;
    - holding (a sensor is suspect): tau_d is frozen at what it learnt and (q, v) are corrected
      with the thesis' slow gain ``l_hold`` (the memory the fault estimators compare with).
    :meth:`coast` runs the model with the frozen tau_d alone. Same call signatures as
    :class:`FullObserver` (the velocity inputs are ignored: a velocity fault must not leak into
    the position estimate) and :class:`PositionObserver`.
    """

    __slots__ = ("q", "v", "tau", "_t", "_h", "_m", "gravity_input", "tracking", "dq", "dv",
                 "track_poles")

    def __init__(self, link: ObserverLink, poles: tuple[float, float, float],
                 l_hold: tuple[float, float], dt: float = 1e-3) -> None:
        if link.model == "lpv-theta2":
            raise ValueError("observer model 'lpv-theta2' is not supported by the disturbance "
                             "observer")
        a = np.asarray(link.a, dtype=float)
        b = float(link.b)
        a3 = np.zeros((3, 3))
        a3[:2, :2] = a
        a3[1, 2] = b
        b3 = np.array([0.0, b, 0.0])
        e_g = np.array([[0.0], [1.0 if link.gravity_input else 0.0], [0.0]])
        c = np.array([[1.0, 0.0, 0.0]])
        gain = observer_gain(a3, c, [-abs(p) for p in poles])
        self._t = _disturbance_rows(a3, b3, e_g, gain, dt)
        self._h = _disturbance_rows(a3, b3, e_g, -np.array([l_hold[0], l_hold[1], 0.0]), dt)
        self._m = _disturbance_rows(a3, b3, e_g, np.zeros(3), dt)
        self.track_poles = np.linalg.eigvals(a3 - gain.reshape(3, 1) @ c)
        self.gravity_input = bool(link.gravity_input)
        self.tracking = True
        self.q = self.v = self.tau = 0.0
        self.dq = self.dv = 0.0

    def reset(self, q: float, v: float) -> None:
        self.q = float(q)
        self.v = float(v)
        self.tau = 0.0

    def _advance(self, rows: tuple[tuple[float, ...], ...], u: float, g0: float, g1: float,
                 y0: float, y1: float) -> None:
        q, v, t = self.q, self.v, self.tau
        r0, r1, r2 = rows
        self.q = r0[0] * q + r0[1] * v + r0[2] * t + r0[3] * u + r0[4] * g0 + r0[5] * g1 + \
            r0[6] * y0 + r0[7] * y1
        self.v = r1[0] * q + r1[1] * v + r1[2] * t + r1[3] * u + r1[4] * g0 + r1[5] * g1 + \
            r1[6] * y0 + r1[7] * y1
        self.tau = r2[0] * q + r2[1] * v + r2[2] * t + r2[3] * u + r2[4] * g0 + r2[5] * g1 + \
            r2[6] * y0 + r2[7] * y1

    def step(self, u: float, g0: float, g1: float, y0: float, y1: float, _v0: float = 0.0,
             _v1: float = 0.0) -> None:
        """One cycle with the position input from y0 (t_{k-1}) to y1 (t_k)."""
        self._advance(self._t if self.tracking else self._h, u, g0, g1, y0, y1)

    def step_tracked(self, u: float, g0: float, g1: float, y0: float, y1: float, v0: float,
                     v1: float) -> None:
        """:meth:`step` (tau_d already carries the mean correction: ``dq``, ``dv`` stay 0)."""
        self.step(u, g0, g1, y0, y1)

    def coast(self, u: float, g0: float, g1: float) -> None:
        self._advance(self._m, u, g0, g1, 0.0, 0.0)


def gravity_function(link: ObserverLink, accel: Callable[[float], float]) -> Callable[[float],
                                                                                     float]:
    """The known gravity input of ``link``'s observer: ``accel`` if it has one, else zero."""
    if link.gravity_input:
        return accel

    def zero(_q: float) -> float:
        return 0.0

    return zero


def spectral_radius(m: FloatArray) -> float:
    """Largest |eigenvalue| (used by tests and reports of the discrete error dynamics)."""
    return float(max(abs(complex(x)) for x in np.linalg.eigvals(m)))

