"""Pole-region LMIs (thesis Eq 3.15-3.22, 5.13-5.17) as cvxpy problems solved by Clarabel.

Owns the generic state-feedback synthesis ``xdot = A_i x + B u, u = K x`` with the closed-loop
poles of every polytope vertex ``A_i`` in a region (decay rate, damping cone, maximum speed),
one Lyapunov matrix ``P`` shared by all vertices (Chilali-Gahinet D-stability with W = K P),
the numerical re-check of every constraint after the solve, and the diagnosis of infeasible
specs. Knows nothing about gimbal links: :mod:`gimbal_rt.synthesis.design` maps links onto it.

Well-posedness (a bare feasibility problem returns an arbitrary interior point):
- objective: minimise sum_j mu_j with ``[[mu_j I, W_j], [W_j^T, P]] >= 0`` (so K_j P K_j^T <= mu_j)
  and ``P >= I``, hence ||K_j||^2 <= mu_j: the least-gain design that meets the region;
- strict inequalities: the region is tightened by a relative margin ``MARGIN`` (1e-3, far above
  Clarabel's 1e-8 tolerances), and every LMI of the *nominal* region is re-checked on the
  returned numbers (largest eigenvalue < 0) instead of trusting the solver status;
- every LMI block matrix is symmetrised explicitly before it is constrained.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

__all__ = ["Region", "Vertex", "SynthesisError", "LmiResult", "synthesize_state_feedback",
           "MARGIN", "region_lmis"]

FloatArray = NDArray[np.float64]
MARGIN = 1e-3  # relative tightening of alpha, max speed and cone in the solved problem


class SynthesisError(ValueError):
    """A spec cannot be met: names the design, link, vertex and constraint."""

    def __init__(self, message: str, *, design: str = "", link: int = 0, vertex: str = "",
                 constraint: str = "") -> None:
        super().__init__(message)
        self.design = design
        self.link = link
        self.vertex = vertex
        self.constraint = constraint


@dataclass(frozen=True)
class Region:
    """Re(s) <= -alpha, Re(s) >= -max_speed, |Im s| <= -Re(s) tan(cone)."""

    alpha: float
    max_speed: float
    cone_deg: float

    def tightened(self, margin: float = MARGIN) -> Region:
        return Region(self.alpha * (1.0 + margin), self.max_speed * (1.0 - margin),
                      self.cone_deg * (1.0 - margin))

    def describe(self, constraint: str) -> str:
        return {
            "decay": f"decay Re(s) <= -{self.alpha:.6g} rad/s (settling time)",
            "max_speed": f"maximum pole speed Re(s) >= -{self.max_speed:.6g} rad/s",
            "cone": f"damping cone of {self.cone_deg:.6g} deg",
            "lyapunov": "P > 0 (Lyapunov)",
        }[constraint]


@dataclass(frozen=True)
class Vertex:
    """One polytope vertex: its name, the varying parameter there, its A matrix and, where the
    input gain is uncertain too, its own B (None: the synthesis' common B)."""

    name: str
    theta: float
    a: FloatArray
    b: FloatArray | None = None

    def b_or(self, b: FloatArray) -> FloatArray:
        return self.b if self.b is not None else b


def _bmat(blocks: list[list[Any]]) -> Any:
    if any(isinstance(b, cp.Expression) for row in blocks for b in row):
        return cp.bmat(blocks)
    return np.block(blocks)


def _sym(m: Any) -> Any:
    return 0.5 * (m + m.T)


def region_lmis(a: FloatArray, b: FloatArray, p: Any, w: Any, region: Region) -> dict[str, Any]:
    """The region LMIs, each of which must be negative definite (Eq 3.16, 3.20, 3.21).

    With X = A P + B W (W = K P): decay X + X^T + 2 alpha P, speed -(X + X^T) - 2 max_speed P,
    cone kron(M, X) + kron(M^T, X^T), M = [[sin t, cos t], [-cos t, sin t]]. Works on cvxpy
    expressions (to constrain) and on numpy arrays (to re-check a solution).
    """
    x = a @ p + b @ w
    s = x + x.T
    th = math.radians(region.cone_deg)
    sn, cs = math.sin(th), math.cos(th)
    d = x - x.T
    cone = _bmat([[sn * s, cs * d], [-cs * d, sn * s]])
    return {
        "decay": _sym(s + 2.0 * region.alpha * p),
        "max_speed": _sym(-s - 2.0 * region.max_speed * p),
        "cone": _sym(cone),
    }


@dataclass(frozen=True)
class LmiResult:
    p: FloatArray
    gains: tuple[FloatArray, ...]  # K_j, one per gain variable
    status: str
    worst: dict[tuple[str, str], float]  # (vertex, constraint) -> max eigenvalue (nominal region)


#: Clarabel's duality-gap tolerances for the one retry of a solve it gave up on (its own
#: default is 1e-8). Why: Clarabel 0.11 (with cvxpy 1.9) ends a badly scaled problem whose gap
#: stalls, e.g. at 8e-7 relative with an objective of 3.7e6 (three crowded poles on link 2),
#: with InsufficientProgress, which cvxpy raises as a SolverError, where earlier releases
#: returned the point as inaccurate; every solution is re-checked numerically (:func:`recheck`)
#: whatever the solver said, so a looser gap cannot let a wrong gain through.
RETRY_GAP_TOL = 1e-6


def _solve(prob: cp.Problem) -> str:
    with warnings.catch_warnings():
        # "Solution may be inaccurate": every solution is re-checked numerically instead.
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            try:
                prob.solve(solver=cp.CLARABEL, tol_gap_abs=RETRY_GAP_TOL,
                           tol_gap_rel=RETRY_GAP_TOL)
            except cp.error.SolverError:
                return "solver_error"
    return str(prob.status)


def synthesize_state_feedback(
    vertices: Sequence[Vertex],
    b: FloatArray,
    region: Region,
    gain_of: Callable[[int], int] | None = None,
    *,
    design: str,
    link: int,
    scale: Sequence[float] | None = None,
) -> LmiResult:
    """Least-gain K_j with every vertex's closed loop A_i + B K_{g(i)} in ``region``.

    ``gain_of(i)`` maps vertex i to its gain variable (default: one robust K for all vertices).
    ``scale``: a diagonal state scaling for one retry when the solver fails numerically (the
    retry's least gain is measured on the scaled state; the region and the checks are the same).
    Raises :class:`SynthesisError` naming the vertex and constraint that cannot be met.
    """
    g_of = gain_of or (lambda i: 0)
    n_gains = max(g_of(i) for i in range(len(vertices))) + 1
    nominal = region
    if not region.alpha < region.max_speed:
        raise SynthesisError(
            f"{design} link {link}, every vertex: {region.describe('decay')} contradicts "
            f"{region.describe('max_speed')}", design=design, link=link,
            vertex=vertices[0].name if len(vertices) == 1 else "all", constraint="decay/max_speed")
    tight = region.tightened()
    status, pv, wv = _least_gain(vertices, b, tight, g_of, n_gains)
    t = None
    if pv is None and scale is not None:
        # Clarabel's NumericalError on a badly scaled problem (fast poles: K spans 1e0-1e4):
        # the same region on the state z = T^-1 x, T = diag(scale), which similarity keeps.
        t = np.diag(np.asarray(scale, dtype=np.float64))
        ti = np.diag(1.0 / np.asarray(scale, dtype=np.float64))
        scaled = [Vertex(v.name, v.theta, ti @ v.a @ t, ti @ v.b_or(b)) for v in vertices]
        status, pv, wv = _least_gain(scaled, ti @ b, tight, g_of, n_gains)
        if pv is not None:
            # back to x: P_x = T P_z T, W_x = W_z T (so K_x = W_x P_x^-1 = K_z T^-1)
            pv, wv = t @ pv @ t, [w @ t for w in wv]
    if pv is None:
        _diagnose(vertices, b, nominal, g_of, n_gains, design=design, link=link, status=status)
    assert pv is not None
    # K = W P^-1 (Eq 3.17); P is symmetric, so K^T = P^-1 W^T.
    ks = tuple(np.asarray(np.linalg.solve(pv, wj.T).T, dtype=np.float64) for wj in wv)
    worst = recheck(vertices, b, nominal, pv, wv, g_of)
    bad = [(k, val) for k, val in worst.items() if not val < 0.0]
    if np.linalg.eigvalsh(pv).min() <= 0.0:
        bad.append((("all", "lyapunov"), float(-np.linalg.eigvalsh(pv).min())))
    if bad:
        (vname, cname), val = max(bad, key=lambda kv: kv[1])
        raise SynthesisError(
            f"{design} link {link}, vertex {vname}: solver returned {status!r} but "
            f"{nominal.describe(cname)} fails on re-check (max eigenvalue {val:.3g})",
            design=design, link=link, vertex=vname, constraint=cname)
    return LmiResult(pv, ks, status, worst)


def _least_gain(vertices: Sequence[Vertex], b: FloatArray, tight: Region,
                g_of: Callable[[int], int], n_gains: int) -> tuple[
                    str, FloatArray | None, list[FloatArray]]:
    """Solve the least-gain problem; (status, P, [W_j]) with P None if the solver gave none."""
    n = vertices[0].a.shape[0]
    m = b.shape[1]
    p = cp.Variable((n, n), symmetric=True)
    ws = [cp.Variable((m, n)) for _ in range(n_gains)]
    mus = cp.Variable(n_gains)
    cons: list[Any] = [p >> np.eye(n)]
    for j, w in enumerate(ws):
        cons.append(_sym(cp.bmat([[mus[j] * np.eye(m), w], [w.T, p]])) >> 0)
    for i, v in enumerate(vertices):
        for f in region_lmis(v.a, v.b_or(b), p, ws[g_of(i)], tight).values():
            cons.append(f << 0)
    prob = cp.Problem(cp.Minimize(cp.sum(mus)), cons)
    status = _solve(prob)
    if p.value is None or any(w.value is None for w in ws):
        return status, None, []
    pv = np.array(p.value, dtype=np.float64)
    return status, 0.5 * (pv + pv.T), [np.array(w.value, dtype=np.float64) for w in ws]


def recheck(vertices: Sequence[Vertex], b: FloatArray, region: Region, p: FloatArray,
            ws: Sequence[FloatArray], g_of: Callable[[int], int]) -> dict[tuple[str, str], float]:
    """Largest eigenvalue of every nominal-region LMI at the numerical solution (must be < 0)."""
    out: dict[tuple[str, str], float] = {}
    for i, v in enumerate(vertices):
        for name, f in region_lmis(v.a, v.b_or(b), p, ws[g_of(i)], region).items():
            out[(v.name, name)] = float(np.linalg.eigvalsh(f).max())
    return out


def _diagnose(vertices: Sequence[Vertex], b: FloatArray, region: Region,
              g_of: Callable[[int], int], n_gains: int, *, design: str, link: int,
              status: str) -> None:
    """Elastic re-solve: each LMI may be violated by s_k >= 0; the ones that must be are named."""
    n = vertices[0].a.shape[0]
    m = b.shape[1]
    p = cp.Variable((n, n), symmetric=True)
    ws = [cp.Variable((m, n)) for _ in range(n_gains)]
    cons: list[Any] = [p >> np.eye(n), cp.trace(p) <= 1e6 * n]
    slacks: list[tuple[str, str, Any]] = []
    for i, v in enumerate(vertices):
        for name, f in region_lmis(v.a, v.b_or(b), p, ws[g_of(i)], region).items():
            s = cp.Variable(nonneg=True)
            cons.append(f << s * np.eye(f.shape[0]))
            slacks.append((v.name, name, s))
    prob = cp.Problem(cp.Minimize(cp.sum(cp.hstack([s for _, _, s in slacks]))), cons)
    _solve(prob)
    vals = [(vn, cn, float(s.value) if s.value is not None else math.inf) for vn, cn, s in slacks]
    vals.sort(key=lambda t: -t[2])
    top = vals[0][2]
    named = [t for t in vals if t[2] > max(1e-6, 1e-3 * top)] or vals[:1]
    parts = [f"vertex {vn}: {region.describe(cn)} (violation {val:.3g})" for vn, cn, val in named]
    vn, cn, _ = named[0]
    raise SynthesisError(
        f"{design} link {link}: spec infeasible (solver status {status!r}); the constraints that "
        f"cannot all hold: " + "; ".join(parts), design=design, link=link, vertex=vn, constraint=cn)
