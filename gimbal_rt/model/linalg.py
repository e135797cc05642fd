"""The few dense linear-algebra steps the service needs at start-up, in numpy alone.

Owns the matrix exponential (observer discretisation), single-output observer pole placement
and a bounded local maximiser (the polishing of the LPV bounds' grid search). scipy has all
three; the service must not load it: under ``mlockall`` every page an import touches stays
resident, and scipy's import would add tens of MiB to the service for three calls made once
(the figure: docs/benchmarks.md "Soak"). Offline tools (synthesis, identification) keep scipy. Each
function is checked against scipy's in tests/test_linalg.py. Must not import scipy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = ["expm", "observer_gain", "maximise_box"]

FloatArray = NDArray[np.float64]

_TAYLOR_TERMS = 18  # with the norm scaled to <= 1/2: truncation 0.5^19 / 19! ~ 1e-23


def expm(a: FloatArray) -> FloatArray:
    """e^A by scaling and squaring of a Taylor series (A scaled to a 1-norm <= 1/2)."""
    a = np.asarray(a, dtype=float)
    norm = float(np.linalg.norm(a, 1))
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = a / (2.0 ** s)
    term = np.eye(a.shape[0])
    out = term.copy()
    for k in range(1, _TAYLOR_TERMS + 1):
        term = term @ x / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def observer_gain(a: FloatArray, c: FloatArray, poles: Sequence[float]) -> FloatArray:
    """L (n,) with eig(A - L C) = ``poles`` for one output row C (Ackermann's formula on the
    dual: L = phi(A) O^-1 e_n, O the observability matrix, phi the wanted characteristic
    polynomial). ValueError if (A, C) is not observable."""
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float).reshape(1, -1)
    n = a.shape[0]
    if len(poles) != n:
        raise ValueError(f"observer_gain: {len(poles)} poles for a state of {n}")
    obs = np.vstack([c @ np.linalg.matrix_power(a, i) for i in range(n)])
    if np.linalg.matrix_rank(obs) < n:
        raise ValueError("observer_gain: (A, C) is not observable")
    coef = np.real(np.poly(np.asarray(poles, dtype=complex)))  # phi(s) = s^n + c1 s^n-1 + ...
    phi = sum(ci * np.linalg.matrix_power(a, n - i) for i, ci in enumerate(coef))
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    return np.asarray(phi @ np.linalg.solve(obs, e_n), dtype=float)


def maximise_box(f: Callable[[FloatArray], float], x0: FloatArray, lo: Sequence[float],
                 hi: Sequence[float], step: float, tol: float = 1e-10) -> tuple[FloatArray, float]:
    """A local maximum of ``f`` in the box [lo, hi] from ``x0``: compass search (each axis
    +-step, the step halved when no move improves) down to ``tol`` times the box's width.
    Needs no derivative, so kinks (sums of absolute values) do not stall it."""
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    x = np.clip(np.asarray(x0, dtype=float), lo_a, hi_a)
    best = float(f(x))
    h = float(step)
    stop = tol * float(np.max(hi_a - lo_a))
    while h > stop:
        moved = False
        for i in range(x.size):
            for sign in (1.0, -1.0):
                y = x.copy()
                y[i] = min(max(y[i] + sign * h, lo_a[i]), hi_a[i])
                val = float(f(y))
                if val > best:
                    x, best, moved = y, val, True
                    break
        if not moved:
            h *= 0.5
    return x, best
