"""The dynamics in linear-in-parameters form, ``Y(q, qd, qdd) theta = tau``, for identification.

Owns the numeric entry points to the generated regressor (``_regressor.py``, derived by
gimbal_rt.model.derive from the same Lagrange derivation as the model), the standard parameter
vector of a :class:`GimbalParams` (:func:`standard_parameters`), the per-axis viscous and
Coulomb friction columns, and the base (identifiable) parameters (:func:`base_map`). Must not
fit anything or hold state (gimbal_rt.identify does the fitting).

Parameters, in this order (``NAMES``): the 27 standard ones of ``derive.STD_NAMES`` (per link,
in its DH frame: the inertia tensor about the joints' common origin, ``lxx .. lzz``, and the
first moment ``m c``, ``mx my mz``), then ``fv1 fv2 fv3`` (N m s/rad) and ``fc1 fc2 fc3``
(N m): tau_f,i = fv_i qd_i + fc_i sign(qd_i). Gravity is a known constant, not a parameter.

Base parameters: the regressor's columns are dependent (joint 1 turns about gravity, link 1's
only inertia seen is about that axis, ...). :func:`base_map` finds them numerically: QR with
column pivoting of Y stacked over random states, numeric rank at a relative tolerance; the
independent columns' parameters, each plus the dependent ones it absorbs, are the base
parameters, ``theta_b = E theta`` with ``Y theta = Y[:, independent] theta_b``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import _regressor as gen
from gimbal_rt.model.params import GimbalParams

__all__ = ["NAMES", "N_STD", "N_PARAMS", "standard_parameters", "parameters",
           "rigid_regressor", "regressor", "BaseMap", "base_map"]

FloatArray = NDArray[np.float64]

N_STD = len(gen.STD_NAMES)
NAMES: tuple[str, ...] = (*gen.STD_NAMES, "fv1", "fv2", "fv3", "fc1", "fc2", "fc3")
N_PARAMS = len(NAMES)
#: Relative singular-value tolerance of the numeric rank (columns are exactly dependent or
#: clearly not: the gap in R's diagonal is many orders of magnitude).
RANK_TOL = 1e-9


def standard_parameters(p: GimbalParams) -> FloatArray:
    """The 27 standard parameters of ``p`` (``derive.STD_NAMES`` order)."""
    out: list[float] = []
    for link in p.links:
        m = link.mass
        c = np.array(link.com, dtype=float)
        inertia = np.array(link.inertia(), dtype=float)
        big_l = inertia + m * (float(c @ c) * np.eye(3) - np.outer(c, c))  # parallel axes
        out += [big_l[0, 0], big_l[0, 1], big_l[0, 2], big_l[1, 1], big_l[1, 2], big_l[2, 2],
                m * c[0], m * c[1], m * c[2]]
    return np.array(out)


def parameters(p: GimbalParams) -> FloatArray:
    """The 33 parameters of ``NAMES``: standard ones, per-axis viscous, per-axis Coulomb."""
    f = p.friction
    coulomb = f.coulomb if f is not None else (0.0, 0.0, 0.0)
    return np.concatenate([standard_parameters(p), np.array(p.viscous_axes, dtype=float),
                           np.array(coulomb, dtype=float)])


def _cols(q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    a = np.atleast_2d(np.asarray(q, dtype=float))
    if a.shape[-1] != 3:
        raise ValueError(f"expected joint values of shape (N, 3), got {a.shape}")
    return a[:, 0], a[:, 1], a[:, 2]


def rigid_regressor(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, gravity: float) -> FloatArray:
    """Y of the rigid-body part, shape (N, 3, 27), for N states ((N, 3) arrays, or one)."""
    cq, cv, ca = _cols(q), _cols(qd), _cols(qdd)
    n = cq[0].shape[0]
    if not (cv[0].shape[0] == ca[0].shape[0] == n):
        raise ValueError("q, qd and qdd must hold the same number of states")
    flat = gen.regressor(*cq, *cv, *ca, float(gravity))
    out = np.empty((n, 3 * N_STD))
    for j, col in enumerate(flat):
        out[:, j] = col  # a constant entry (0, a number) broadcasts
    return out.reshape(n, 3, N_STD)


def regressor(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, gravity: float) -> FloatArray:
    """The full Y, shape (N, 3, 33): rigid body, then viscous and Coulomb columns per axis."""
    rigid = rigid_regressor(q, qd, qdd, gravity)
    v = np.atleast_2d(np.asarray(qd, dtype=float))
    n = rigid.shape[0]
    fr = np.zeros((n, 3, 6))
    for i in range(3):
        fr[:, i, i] = v[:, i]
        fr[:, i, 3 + i] = np.sign(v[:, i])
    return np.concatenate([rigid, fr], axis=2)


@dataclass(frozen=True)
class BaseMap:
    """The base parameters: ``independent`` indices into NAMES (the regressor's columns kept),
    ``e`` (n_base x 33) with ``theta_b = e @ theta``."""

    independent: tuple[int, ...]
    e: FloatArray

    @property
    def size(self) -> int:
        return len(self.independent)

    def names(self) -> list[str]:
        """Each base parameter as the combination of NAMES it stands for."""
        out = []
        for r, j in enumerate(self.independent):
            terms = [NAMES[j]]
            for k in range(N_PARAMS):
                c = float(self.e[r, k])
                if k != j and abs(c) > 1e-9:
                    terms.append(f"{'+' if c > 0 else '-'} {_coef(abs(c))}{NAMES[k]}")
            out.append(" ".join(terms))
        return out

    def base(self, theta: ArrayLike) -> FloatArray:
        return np.asarray(self.e @ np.asarray(theta, dtype=float))

    def columns(self, y: FloatArray) -> FloatArray:
        """The base regressor: Y's independent columns (``y``: (..., 33))."""
        return np.asarray(y[..., list(self.independent)])


def _coef(c: float) -> str:
    return "" if abs(c - 1.0) < 1e-9 else f"{c:.6g} "


@lru_cache(maxsize=4)
def base_map(gravity: float = 9.81, seed: int = 0, states: int = 200) -> BaseMap:
    """The base parameters of the regressor (see the module docstring), from ``states``
    random states of a fixed ``seed`` (deterministic)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (states, 3))
    qd = rng.normal(0.0, 2.0, (states, 3))
    qdd = rng.normal(0.0, 20.0, (states, 3))
    y = regressor(q, qd, qdd, gravity).reshape(3 * states, N_PARAMS)
    y = y / np.maximum(np.linalg.norm(y, axis=0), 1e-300)  # column scale does not decide rank
    _, r, perm = scipy.linalg.qr(y, mode="economic", pivoting=True)
    d = np.abs(np.diag(r))
    rank = int(np.sum(d > RANK_TOL * d[0]))
    ind, dep = perm[:rank], perm[rank:]
    beta = scipy.linalg.solve_triangular(r[:rank, :rank], r[:rank, rank:])
    # undo the column scaling: Y_dep = Y_ind beta in unscaled columns
    scale = np.linalg.norm(regressor(q, qd, qdd, gravity).reshape(3 * states, N_PARAMS),
                           axis=0)
    scale = np.where(scale > 0.0, scale, 1.0)
    beta = beta * scale[dep][None, :] / scale[ind][:, None]
    beta[np.abs(beta) < 1e-10] = 0.0
    order = np.argsort(ind)  # base parameters in NAMES order
    ind, beta = ind[order], beta[order]
    e = np.zeros((rank, N_PARAMS))
    for r_i, j in enumerate(ind):
        e[r_i, j] = 1.0
        e[r_i, dep] = beta[r_i]
    return BaseMap(tuple(int(j) for j in ind), e)
