"""The simulation-oriented Lagrange model B(q) qdd + C(q, qd) qd + F_v qd + g(q) = tau (Eq 2.4).

Owns the numeric entry points to the generated expressions of ``_generated.py``: inertia tensor
(Eq 2.6), Coriolis matrix from Christoffel symbols (Eq 2.14-2.15), gravity torque (Eq 2.16-2.18),
forward dynamics (Eq 2.5), energies, and the friction curve of a plant file
(:func:`friction_torque`: Stribeck plus viscous, added outside the generated code, which takes
only the scalar viscous term). Parameters are inputs (default: the shipped ones), so a changed
mass needs no regeneration. Must not integrate or hold state (see integrator.py, which also
owns sticking).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import _generated as gen
from gimbal_rt.model.params import GimbalParams, default_params

__all__ = [
    "coefficients", "mass_matrix", "coriolis_matrix", "gravity_torque", "forward_dynamics",
    "forward_dynamics_scalar", "frictionless_dynamics_scalar", "friction_torque",
    "potential_energy", "kinetic_energy",
]

FloatArray = NDArray[np.float64]
ScalarDynamics = Callable[[float, float, float, float, float, float, float, float, float],
                          tuple[float, float, float]]


@lru_cache(maxsize=16)
def coefficients(params: GimbalParams | None = None) -> tuple[float, ...]:
    """Parameter-only coefficients of the generated polynomials, computed once per parameter set."""
    p = params if params is not None else default_params()
    return tuple(float(x) for x in gen.coefficients(p.as_vector()))


def _q(q: ArrayLike) -> tuple[float, float, float]:
    a = q if isinstance(q, np.ndarray | list | tuple) else np.asarray(q, dtype=float)
    if len(a) != 3:
        raise ValueError(f"expected 3 joint values, got {len(a)}")
    return float(a[0]), float(a[1]), float(a[2])


def mass_matrix(q: ArrayLike, params: GimbalParams | None = None) -> FloatArray:
    """B(q), the 3x3 symmetric positive definite inertia tensor of Eq 2.6 (kg m^2)."""
    b11, b12, b13, b22, b23, b33 = gen.mass_matrix(*_q(q), coefficients(params))
    return np.array([[b11, b12, b13], [b12, b22, b23], [b13, b23, b33]])


def coriolis_matrix(q: ArrayLike, qd: ArrayLike, params: GimbalParams | None = None) -> FloatArray:
    """C(q, qd) of Eq 2.14-2.15 (Christoffel symbols of the first kind, Appendix A's sign)."""
    return np.array(gen.coriolis_matrix(*_q(q), *_q(qd), coefficients(params))).reshape(3, 3)


def gravity_torque(q: ArrayLike, params: GimbalParams | None = None) -> FloatArray:
    """g(q) = dV/dq of Eq 2.16-2.18 (N m); g0 = [0, 0, g] with z0 pointing down."""
    return np.array(gen.gravity(*_q(q), coefficients(params)))


def potential_energy(q: ArrayLike, params: GimbalParams | None = None) -> float:
    """V(q) = -sum m_i g0^T p_i (J), whose gradient is :func:`gravity_torque`."""
    return float(gen.potential(*_q(q), coefficients(params))[0])


def kinetic_energy(q: ArrayLike, qd: ArrayLike, params: GimbalParams | None = None) -> float:
    """T = 1/2 qd^T B(q) qd (J)."""
    v = np.asarray(qd, dtype=float)
    return 0.5 * float(v @ mass_matrix(q, params) @ v)


@lru_cache(maxsize=16)
def forward_dynamics_scalar(params: GimbalParams | None = None) -> ScalarDynamics:
    """The generated qdd = f(q1, q2, q3, qd1, qd2, qd3, t1, t2, t3) of ``params`` on floats.

    The fast path (the plant integrates with it); its coefficients are bound once per
    parameter set. With ``params.friction`` (a plant file), the friction of
    :func:`friction_torque` is subtracted from the torque first: the slipping dynamics,
    sign(0) = 0, without sticking (gimbal_rt.model.integrator.Plant handles that).
    """
    p = params if params is not None else default_params()
    if p.friction is None:
        f: ScalarDynamics = gen.make_forward_dynamics(coefficients(p), p.viscous)
        return f
    f0 = frictionless_dynamics_scalar(p)

    def slipping(q1: float, q2: float, q3: float, v1: float, v2: float, v3: float,
                 t1: float, t2: float, t3: float) -> tuple[float, float, float]:
        f1, f2, f3 = friction_torque((v1, v2, v3), p)
        return f0(q1, q2, q3, v1, v2, v3, t1 - f1, t2 - f2, t3 - f3)

    return slipping


@lru_cache(maxsize=16)
def frictionless_dynamics_scalar(params: GimbalParams | None = None) -> ScalarDynamics:
    """qdd = B^-1 (tau - C qd - g) of ``params`` with no friction at all (the generated code with
    f_v = 0): what a plant with its own friction model feeds ``tau - tau_f``."""
    p = params if params is not None else default_params()
    f: ScalarDynamics = gen.make_forward_dynamics(coefficients(p), 0.0)
    return f


def friction_torque(qd: ArrayLike, params: GimbalParams | None = None
                    ) -> tuple[float, float, float]:
    """Joint friction torque (N m) of a moving joint, per axis:
    ``viscous*qd + (coulomb + (static - coulomb) exp(-(qd/vs)^2)) sign(qd)``, sign(0) = 0.

    At qd = 0 a joint of a plant with static friction may stick; this curve does not say so
    (the integrator decides, gimbal_rt.model.integrator)."""
    p = params if params is not None else default_params()
    v = _q(qd)
    f = p.friction
    if f is None:
        fv = p.viscous
        return fv * v[0], fv * v[1], fv * v[2]
    out = []
    for i in range(3):
        x = v[i]
        t = f.viscous[i] * x
        if x != 0.0 and f.static[i] > 0.0:
            c = f.coulomb[i]
            r = x / f.stribeck_velocity[i]
            t += math.copysign(c + (f.static[i] - c) * math.exp(-r * r), x)
        out.append(t)
    return out[0], out[1], out[2]


def forward_dynamics(
    q: ArrayLike, qd: ArrayLike, tau: ArrayLike, params: GimbalParams | None = None
) -> FloatArray:
    """qdd = B(q)^-1 [tau - C(q, qd) qd - F_v qd - g(q)] (Eq 2.5); with a plant's friction
    the whole :func:`friction_torque` in place of F_v qd (slipping, no sticking)."""
    return np.array(forward_dynamics_scalar(params)(*_q(q), *_q(qd), *_q(tau)))
