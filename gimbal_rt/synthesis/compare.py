"""Our observer gains next to the ones the thesis reports (Eq 5.32-5.34), for docs/gains.md.

Owns the comparison only: it re-solves the thesis' Appendix C LMIs exactly as written (pure
feasibility, the thesis' rounded A matrices, the beta = alpha + 1 strip of the link-3 C = I
design) with Clarabel, to show that a feasibility problem returns an arbitrary point, and puts
the error poles of all three variants side by side. ``python -m gimbal_rt.synthesis.compare``
prints the markdown table. Must not be used by the service.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from gimbal_rt.synthesis.gains import Gains
from gimbal_rt.synthesis.lmi import _sym

__all__ = ["THESIS_GAINS", "Row", "comparison_rows", "markdown_table", "thesis_feasibility"]

FloatArray = NDArray[np.float64]

# Gains as printed in the thesis (Section 5.3), C = I observers as 2x2, C = [1 0] as (2,).
THESIS_GAINS: dict[str, FloatArray] = {
    "link3 C=I (Eq 5.32)": np.array([[-2.1724, -1.0000], [0.0, 534.0781]]),
    "link1 C=I (Eq 5.33)": np.array([[-1.0357, -1.0000], [0.0, 8.9771]]),
    "link3 C=[1 0] (Eq 5.34)": np.array([-1.9399, 0.8465]),
}
# The thesis' own plant numbers (Appendix C): A3 = [0 1; 0 -536.2505], link 1 vertices
# -10.21 / -11.28, and the observer A of link 1 at theta1_mid = -10.745 (Eq 5.18).
_TH_A3 = np.array([[0.0, 1.0], [0.0, -536.2505]])
_TH_A1 = (np.array([[0.0, 1.0], [0.0, -10.21]]), np.array([[0.0, 1.0], [0.0, -11.28]]))
_TH_A1_MID = np.array([[0.0, 1.0], [0.0, -10.745]])


def _thesis_lmis(a_list: list[FloatArray], c: FloatArray, alpha: float, cone_deg: float,
                 beta: float | None) -> FloatArray:
    """Appendix C as written: P >= 0, decay, cone, optional Re >= -beta; no objective."""
    n, p_dim = 2, c.shape[0]
    p = cp.Variable((n, n), symmetric=True)
    w = cp.Variable((p_dim, n))
    th = math.radians(cone_deg)
    m = np.array([[math.sin(th), math.cos(th)], [-math.cos(th), math.sin(th)]])
    cons = [p >> 0]
    for a in a_list:
        at, bt = a.T, c.T
        x = at @ p + bt @ w
        cons.append(_sym(x + x.T + 2 * alpha * p) << 0)
        if beta is not None:
            cons.append(_sym(-x - x.T - 2 * beta * p) << 0)
        cons.append(_sym(cp.kron(m, x) + cp.kron(m.T, x.T)) << 0)
    prob = cp.Problem(cp.Minimize(0), cons)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore")
        prob.solve(solver=cp.CLARABEL)
    if p.value is None:
        raise RuntimeError(f"thesis LMIs infeasible for Clarabel ({prob.status})")
    k = np.linalg.solve(np.asarray(p.value), np.asarray(w.value).T).T
    return np.asarray(k.T, dtype=np.float64)  # L = (W P^-1)^T (Eq 5.17)


def thesis_feasibility() -> dict[str, FloatArray]:
    """The three thesis designs re-solved as pure feasibility problems with Clarabel."""
    return {
        "link3 C=I (Eq 5.32)": _thesis_lmis([_TH_A3], np.eye(2), 4 / 2.5, 5.0, 4 / 2.5 + 1.0),
        "link1 C=I (Eq 5.33)": _thesis_lmis(list(_TH_A1), np.eye(2), 4 / 5.0, 5.0, None),
        "link3 C=[1 0] (Eq 5.34)": _thesis_lmis([_TH_A3], np.array([[1.0, 0.0]]), 4 / 2.5, 5.0,
                                                None).ravel(),
    }


@dataclass(frozen=True)
class Row:
    name: str
    source: str
    gain: FloatArray
    poles: tuple[complex, ...]


def _poles(a: FloatArray, gain: FloatArray) -> tuple[complex, ...]:
    lmat = gain if gain.ndim == 2 else np.outer(gain, [1.0, 0.0])
    ev = np.linalg.eigvals(a + lmat)
    return tuple(complex(z) for z in sorted(ev, key=lambda z: -z.real))


def comparison_rows(g: Gains) -> list[Row]:
    """Thesis-reported, thesis-LMIs-with-Clarabel, and ours, each with its error poles.

    Thesis gains are evaluated on the thesis' A matrices; ours on our model's.
    """
    ours = {
        "link3 C=I (Eq 5.32)": (g.observer.link3.a, g.observer.link3.l_full),
        "link1 C=I (Eq 5.33)": (g.observer.link1.a, g.observer.link1.l_full),
        "link3 C=[1 0] (Eq 5.34)": (g.observer.link3.a, g.observer.link3.l_position),
    }
    th_a = {"link3 C=I (Eq 5.32)": _TH_A3, "link1 C=I (Eq 5.33)": _TH_A1_MID,
            "link3 C=[1 0] (Eq 5.34)": _TH_A3}
    feas = thesis_feasibility()
    rows = []
    for name, reported in THESIS_GAINS.items():
        rows.append(Row(name, "thesis (SeDuMi, reported)", reported, _poles(th_a[name], reported)))
        rows.append(Row(name, "thesis LMIs, Clarabel", feas[name], _poles(th_a[name], feas[name])))
        a, lg = ours[name]
        rows.append(Row(name, "ours (least gain)", lg, _poles(a, lg)))
    return rows


def _fmt_gain(x: FloatArray) -> str:
    if x.ndim == 1:
        return "[" + ", ".join(f"{v:.4g}" for v in x) + "]"
    return "[" + "; ".join(" ".join(f"{v:.4g}" for v in r) for r in x) + "]"


def _fmt_poles(p: tuple[complex, ...]) -> str:
    return ", ".join(f"{z.real:.4g}" if abs(z.imag) < 1e-9 else f"{z.real:.4g}{z.imag:+.3g}j"
                     for z in p)


def markdown_table(g: Gains) -> str:
    lines = ["| observer | source | L | error poles A + L C (1/s) | norm of L |",
             "|---|---|---|---|---|"]
    for r in comparison_rows(g):
        lines.append(f"| {r.name} | {r.source} | {_fmt_gain(r.gain)} | {_fmt_poles(r.poles)} "
                     f"| {np.linalg.norm(r.gain):.4g} |")
    return "\n".join(lines)


def main() -> int:
    from gimbal_rt.model import default_params
    from gimbal_rt.synthesis.gains import default_gains

    print(markdown_table(default_gains(default_params())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
