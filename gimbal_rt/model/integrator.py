"""Time integration of the full model: the simulated plant behind the emulated drives.

Owns :class:`Plant`, the one physics state of a simulation, advanced one control period at a
time with the torque held constant over it (zero-order hold, as a drive applies its target
torque from SYNC to SYNC). Must not know about sensors, buses or controllers.

Scheme: classical Runge-Kutta 4, one step per 1 ms period by default (``substeps``; a longer
period is split into steps of at most ``MAX_STEP`` = 1 ms). Why that is
enough although link 3's mechanical time constant is I3/f_v = 1.86 ms (lambda = -536 1/s, the
stiffest mode): lambda h = -0.54 is far inside RK4's stability limit (|lambda h| < 2.78), its
amplification there is within 6e-4 of exp(lambda h), and that error acts on a velocity transient
that decays within a few steps. Position is what accumulates, and measured against a tight
``solve_ivp`` reference (DOP853, rtol 1e-12) one RK4 step per period is within 2e-9 rad after 1 s
under constant, switching and sinusoidal torque (velocity 1e-6 rad/s); two sub-steps gain 20x
more accuracy nobody needs at twice the cost (tests/test_model_physics.py checks < 1e-6 rad).
The torque changes only at period boundaries (zero-order hold), so within a step the dynamics
are smooth, which is what RK4 needs. An implicit scheme buys nothing for a mildly stiff plant.
The arithmetic is plain float code in a fixed order, so a run is bit-for-bit repeatable.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model.dynamics import forward_dynamics_scalar
from gimbal_rt.model.params import GimbalParams, default_params

__all__ = ["Plant", "MAX_STEP"]

#: Longest RK4 step (s) the plant takes: a longer period is split into equal sub-steps.
MAX_STEP = 1e-3


class Plant:
    """The gimbal's true state (q, qd), advanced by :meth:`step` one period ``dt`` at a time.

    ``state`` is (q1, q2, q3, qd1, qd2, qd3) as floats (the fast read); ``q``, ``qd`` are numpy
    copies of it; ``t`` is the simulated time and ``k`` the number of steps taken.
    """

    def __init__(
        self,
        params: GimbalParams | None = None,
        q0: ArrayLike = (0.0, 0.0, 0.0),
        qd0: ArrayLike = (0.0, 0.0, 0.0),
        dt: float = 1e-3,
        substeps: int | None = None,
    ) -> None:
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if substeps is None:
            # As many RK4 steps as keep h <= MAX_STEP (lambda h >= -0.54 on link 3).
            substeps = max(1, math.ceil(dt / MAX_STEP - 1e-9))
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.params = params if params is not None else default_params()
        self._f = forward_dynamics_scalar(self.params)
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.k = 0
        self.reset(q0, qd0)

    def reset(self, q0: ArrayLike, qd0: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        q = np.asarray(q0, dtype=float).reshape(3)
        qd = np.asarray(qd0, dtype=float).reshape(3)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise ValueError("initial state must be finite")
        self._s = [float(q[0]), float(q[1]), float(q[2]), float(qd[0]), float(qd[1]), float(qd[2])]
        self.k = 0

    @property
    def q(self) -> NDArray[np.float64]:
        """Joint angles (rad), a copy."""
        return np.array(self._s[:3])

    @property
    def qd(self) -> NDArray[np.float64]:
        """Joint rates (rad/s), a copy."""
        return np.array(self._s[3:])

    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def state(self) -> tuple[float, float, float, float, float, float]:
        """(q1, q2, q3, qd1, qd2, qd3) as Python floats."""
        s = self._s
        return (s[0], s[1], s[2], s[3], s[4], s[5])

    def step(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        """Advance one period with ``tau`` (N m, 3 values) held constant."""
        t1, t2, t3 = float(tau[0]), float(tau[1]), float(tau[2])
        f = self._f
        h = self.dt / self.substeps
        h2 = 0.5 * h
        h6 = h / 6.0
        q1, q2, q3, v1, v2, v3 = self._s
        for _ in range(self.substeps):
            a1, a2, a3 = f(q1, q2, q3, v1, v2, v3, t1, t2, t3)
            b1, b2, b3 = f(q1 + h2 * v1, q2 + h2 * v2, q3 + h2 * v3,
                           v1 + h2 * a1, v2 + h2 * a2, v3 + h2 * a3, t1, t2, t3)
            w1, w2, w3 = v1 + h2 * a1, v2 + h2 * a2, v3 + h2 * a3
            c1, c2, c3 = f(q1 + h2 * w1, q2 + h2 * w2, q3 + h2 * w3,
                           v1 + h2 * b1, v2 + h2 * b2, v3 + h2 * b3, t1, t2, t3)
            x1, x2, x3 = v1 + h2 * b1, v2 + h2 * b2, v3 + h2 * b3
            y1, y2, y3 = v1 + h * c1, v2 + h * c2, v3 + h * c3
            d1, d2, d3 = f(q1 + h * x1, q2 + h * x2, q3 + h * x3, y1, y2, y3, t1, t2, t3)
            q1 += h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1)
            q2 += h6 * (v2 + 2.0 * w2 + 2.0 * x2 + y2)
            q3 += h6 * (v3 + 2.0 * w3 + 2.0 * x3 + y3)
            v1 += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            v2 += h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            v3 += h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
        self._s = [q1, q2, q3, v1, v2, v3]
        self.k += 1


def rhs(
    params: GimbalParams | None = None,
) -> Callable[[float, NDArray[np.float64], NDArray[np.float64]], list[float]]:
    """The first-order ODE x' = f(t, x, tau) for scipy's solve_ivp (reference integrations)."""
    fd = forward_dynamics_scalar(params)

    def f(_t: float, x: NDArray[np.float64], tau: NDArray[np.float64]) -> list[float]:
        a = fd(float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(x[4]), float(x[5]),
               float(tau[0]), float(tau[1]), float(tau[2]))
        return [float(x[3]), float(x[4]), float(x[5]), a[0], a[1], a[2]]

    return f
