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

Friction of a plant file (``GimbalParams.friction``: Stribeck curve plus viscous per axis,
gimbal_rt.model.dynamics.friction_torque) is stepped by :class:`StickSlip`, an event-based
stick/slip switch per axis inside the same RK4: over a step each moving joint keeps the friction
direction it had at the step's start (so the right-hand side stays smooth within the step); a
joint whose velocity reaches zero within the step ends it there (the crossing located by
interpolating its velocity, the step split at it), and its remaining velocity is removed by a
plastic impulse on that joint alone (``B dv = e_i p``, which never adds kinetic energy). A
joint at rest is held (its acceleration constrained to zero, the others solved with the
reduced mass matrix; the constraint force is the stiction torque) while that torque is at most
its breakaway torque ``static``; otherwise it breaks away in the direction of the torque. A
stuck joint's velocity is exactly 0.0 and its angle does not change. Parameters without
``friction`` (the shipped file) take the smooth path above, unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import _generated as gen
from gimbal_rt.model.dynamics import (
    coefficients,
    forward_dynamics_scalar,
    frictionless_dynamics_scalar,
)
from gimbal_rt.model.params import GimbalParams, default_params

__all__ = ["Plant", "MAX_STEP", "StickSlip", "MAX_EVENTS"]

#: Longest RK4 step (s) the plant takes: a longer period is split into equal sub-steps.
MAX_STEP = 1e-3
#: Stick/slip events located per RK4 step; beyond them a joint that stops ends the step at rest.
MAX_EVENTS = 6

State = list[float]  # q1, q2, q3, qd1, qd2, qd3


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
        self._stick = StickSlip(self.params) if self.params.friction is not None else None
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

    @property
    def stuck(self) -> tuple[bool, bool, bool]:
        """Per axis: at rest on a joint with static friction (held by it)."""
        if self._stick is None:
            return (False, False, False)
        st, s = self._stick.sticky, self._s
        return (st[0] and s[3] == 0.0, st[1] and s[4] == 0.0, st[2] and s[5] == 0.0)

    def step(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        """Advance one period with ``tau`` (N m, 3 values) held constant."""
        t1, t2, t3 = float(tau[0]), float(tau[1]), float(tau[2])
        if self._stick is not None:
            h = self.dt / self.substeps
            s = self._s
            for _ in range(self.substeps):
                s = self._stick.advance(s, (t1, t2, t3), h)
            self._s = s
            self.k += 1
            return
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


class StickSlip:
    """One RK4 step of a plant with Coulomb/static friction (see the module docstring)."""

    def __init__(self, params: GimbalParams) -> None:
        f = params.friction
        if f is None:
            raise ValueError("StickSlip needs a plant with friction (GimbalParams.friction)")
        self._f0 = frictionless_dynamics_scalar(params)
        self._k = coefficients(params)
        self.fv = f.viscous
        self.fc = f.coulomb
        self.fs = f.static
        self.vs = f.stribeck_velocity
        self.sticky = f.sticky
        #: Stick/slip events located so far (a joint stopping within a step).
        self.events = 0

    # -------------------------------------------------------------- dynamics of one mode
    def _binv(self, q1: float, q2: float, q3: float) -> list[list[float]]:
        b11, b12, b13, b22, b23, b33 = gen.mass_matrix(q1, q2, q3, self._k)
        a11 = b22 * b33 - b23 * b23
        a12 = b13 * b23 - b12 * b33
        a13 = b12 * b23 - b13 * b22
        a22 = b11 * b33 - b13 * b13
        a23 = b12 * b13 - b11 * b23
        a33 = b11 * b22 - b12 * b12
        inv = 1.0 / (b11 * a11 + b12 * a12 + b13 * a13)
        return [[a11 * inv, a12 * inv, a13 * inv], [a12 * inv, a22 * inv, a23 * inv],
                [a13 * inv, a23 * inv, a33 * inv]]

    def accel(self, s: Sequence[float], tau: Sequence[float], stuck: Sequence[bool],
              d: Sequence[float]) -> tuple[list[float], list[float]]:
        """(qdd, stiction torque per axis) at state ``s``: the joints ``stuck`` held (qdd 0,
        the torque holding them returned), the others slipping with friction direction ``d``."""
        r = [0.0, 0.0, 0.0]
        for i in range(3):
            t = tau[i]
            if not stuck[i]:
                v = s[3 + i]
                t -= self.fv[i] * v
                if self.sticky[i]:
                    c = self.fc[i]
                    x = v / self.vs[i]
                    t -= (c + (self.fs[i] - c) * math.exp(-x * x)) * d[i]
            r[i] = t
        a = list(self._f0(s[0], s[1], s[2], s[3], s[4], s[5], r[0], r[1], r[2]))
        lam = [0.0, 0.0, 0.0]
        held = [i for i in range(3) if stuck[i]]
        if not held:
            return a, lam
        m = self._binv(s[0], s[1], s[2])
        # a_held = a_free_held - M_SS lam = 0: the stiction torque lam, then the others' qdd.
        if len(held) == 1:
            i = held[0]
            lam[i] = a[i] / m[i][i]
        elif len(held) == 2:
            i, j = held
            det = m[i][i] * m[j][j] - m[i][j] * m[j][i]
            lam[i] = (m[j][j] * a[i] - m[i][j] * a[j]) / det
            lam[j] = (m[i][i] * a[j] - m[j][i] * a[i]) / det
        else:
            b11, b12, b13, b22, b23, b33 = gen.mass_matrix(s[0], s[1], s[2], self._k)
            lam = [b11 * a[0] + b12 * a[1] + b13 * a[2], b12 * a[0] + b22 * a[1] + b23 * a[2],
                   b13 * a[0] + b23 * a[1] + b33 * a[2]]
        for j in range(3):
            if stuck[j]:
                continue
            a[j] -= m[j][0] * lam[0] + m[j][1] * lam[1] + m[j][2] * lam[2]
        for i in held:
            a[i] = 0.0
        return a, lam

    def modes(self, s: Sequence[float], tau: Sequence[float]
              ) -> tuple[list[bool], list[float]]:
        """(stuck, friction direction) per axis at ``s``: a sticky joint at rest stays held
        unless the torque holding it exceeds ``static``; the worst such joint breaks away
        first (in the direction of that torque) and the rest are judged again without it."""
        stuck = [self.sticky[i] and s[3 + i] == 0.0 for i in range(3)]
        d = [math.copysign(1.0, s[3 + i]) if s[3 + i] != 0.0 else 0.0 for i in range(3)]
        while any(stuck):
            _, lam = self.accel(s, tau, stuck, d)
            worst, excess = -1, 0.0
            for i in range(3):
                if stuck[i] and abs(lam[i]) - self.fs[i] > excess:
                    worst, excess = i, abs(lam[i]) - self.fs[i]
            if worst < 0:
                break
            stuck[worst] = False
            d[worst] = math.copysign(1.0, lam[worst])
        return stuck, d

    def rk4(self, s: Sequence[float], tau: Sequence[float], h: float, stuck: Sequence[bool],
            d: Sequence[float]) -> State:
        """One classical RK4 step of length ``h`` in the mode (``stuck``, ``d``)."""
        h2 = 0.5 * h
        a, _ = self.accel(s, tau, stuck, d)
        s2 = [s[0] + h2 * s[3], s[1] + h2 * s[4], s[2] + h2 * s[5],
              s[3] + h2 * a[0], s[4] + h2 * a[1], s[5] + h2 * a[2]]
        b, _ = self.accel(s2, tau, stuck, d)
        s3 = [s[0] + h2 * s2[3], s[1] + h2 * s2[4], s[2] + h2 * s2[5],
              s[3] + h2 * b[0], s[4] + h2 * b[1], s[5] + h2 * b[2]]
        c, _ = self.accel(s3, tau, stuck, d)
        s4 = [s[0] + h * s3[3], s[1] + h * s3[4], s[2] + h * s3[5],
              s[3] + h * c[0], s[4] + h * c[1], s[5] + h * c[2]]
        e, _ = self.accel(s4, tau, stuck, d)
        h6 = h / 6.0
        out = [0.0] * 6
        for i in range(3):
            out[i] = s[i] + h6 * (s[3 + i] + 2.0 * s2[3 + i] + 2.0 * s3[3 + i] + s4[3 + i])
            out[3 + i] = s[3 + i] + h6 * (a[i] + 2.0 * b[i] + 2.0 * c[i] + e[i])
        for i in range(3):
            if stuck[i]:  # held: exactly at rest where it was
                out[i] = s[i]
                out[3 + i] = 0.0
        return out

    def stop(self, s: State, i: int, stuck: Sequence[bool]) -> None:
        """Bring joint ``i`` to rest by an impulse on it alone (the others free but the held
        ones): B dv = e_i p with dv_i = -v_i, the plastic stop, which only removes energy."""
        v = s[3 + i]
        free = [j for j in range(3) if not stuck[j] and j != i]
        if free and v != 0.0:
            b11, b12, b13, b22, b23, b33 = gen.mass_matrix(s[0], s[1], s[2], self._k)
            big = np.array([[b11, b12, b13], [b12, b22, b23], [b13, b23, b33]])
            idx = [i, *free]
            # The held joints take whatever impulse keeps them still: only the free rows and
            # columns of B enter, dv_F = (B_FF)^-1 e_i p.
            sub = np.linalg.inv(big[np.ix_(idx, idx)])
            p = -v / float(sub[0, 0])
            for n, j in enumerate(free, start=1):
                s[3 + j] += float(sub[n, 0]) * p
        s[3 + i] = 0.0

    def advance(self, s: Sequence[float], tau: Sequence[float], h: float) -> State:
        """The state after ``h`` seconds under ``tau``, stick/slip events located."""
        cur = list(s)
        remaining = h
        for event in range(MAX_EVENTS + 1):
            stuck, d = self.modes(cur, tau)
            if stuck[0] and stuck[1] and stuck[2]:
                return cur  # every joint held: nothing moves this step
            nxt = self.rk4(cur, tau, remaining, stuck, d)
            stopped = [i for i in range(3) if self.sticky[i] and not stuck[i]
                       and nxt[3 + i] * d[i] <= 0.0]
            if not stopped:
                return nxt
            moving = [i for i in stopped if cur[3 + i] != 0.0]
            if not moving or event == MAX_EVENTS:
                # A joint that broke away and stopped again within one step, or too many
                # events: the step ends with it at rest.
                for i in stopped:
                    self.stop(nxt, i, stuck)
                return nxt
            frac, first = 2.0, -1
            for i in moving:
                v0, v1 = cur[3 + i], nxt[3 + i]
                f = v0 / (v0 - v1)
                if f < frac:
                    frac, first = f, i
            frac = min(max(frac, 0.0), 1.0)
            hs = frac * remaining
            if hs > 0.0:
                cur = self.rk4(cur, tau, hs, stuck, d)
            self.stop(cur, first, stuck)
            self.events += 1
            remaining -= hs
            if remaining <= 1e-12 * h:
                return cur
        return cur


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
