"""Verification of a set of gains, independent of how they were found (thesis 3.3, 5.2).

Runs on every synthesis and in the tests; works on a loaded gains file just as well. Checks:
- continuous time: closed-loop (controller) and estimation-error (observer) poles at every
  polytope vertex and on a dense grid of the varying parameter, inside the design region
  (Re <= -alpha, Re >= -max_pole_speed, inside the cone). For link 2 the grid is over q2 and
  goes through the scheduling function: K(h(q2)) at the A(theta2(q2)) that produced h;
- discrete time at the spec's sample time with the fieldbus delay (torque computed from the
  TPDO of SYNC k acts from SYNC k + delay): the delay-augmented closed loop is stable and its
  dominant poles are where the continuous design put them (relative shift <= the spec's
  ``dominant_tolerance``, default DOMINANT_TOL); with a spec ``uncertainty``, the controllers
  are checked so at every vertex of the widened polytope too (:func:`uncertain_vertices`);
- observers are slow on purpose: every default observer's slowest error pole is in
  [alpha, (1 + OBSERVER_SLOW_TOL) alpha] at every vertex (the FTC needs them slower than the
  fault estimation, thesis Fig 5.10).
Must not solve LMIs and must not change the gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from gimbal_rt.model import ControlModel
from gimbal_rt.synthesis.gains import ControllerGains, ObserverGains, ObserverLink, RegionReport
from gimbal_rt.synthesis.lmi import SynthesisError
from gimbal_rt.synthesis.spec import DOMINANT_TOL, DesignSpec, LoopSpec, Uncertainty

__all__ = ["VerificationError", "DOMINANT_TOL", "OBSERVER_SLOW_TOL", "GRID", "verify_all",
           "augmented", "delay_closed_loop", "region_violation", "controller_grid",
           "uncertain_vertices"]

FloatArray = NDArray[np.float64]
OBSERVER_SLOW_TOL = 0.20  # slowest observer pole at most 20 % faster than alpha
GRID = 801  # points of each parameter grid
_EPS = 1e-9  # relative numerical tolerance of the eigenvalue checks


def _eig(m: FloatArray) -> NDArray[np.complex128]:
    """Eigenvalues (of one matrix or a stack) as complex128, whatever numpy returns."""
    return np.asarray(np.linalg.eigvals(m), dtype=np.complex128)


class VerificationError(SynthesisError):
    """Gains that do not meet the spec they claim; names design, link, vertex and check."""


def augmented(theta_a: float, theta_b: float) -> FloatArray:
    """I-PD augmented plant matrix of Eq 3.13, state [q, qd, xi], xi_dot = q - r."""
    return np.array([[0.0, 1.0, 0.0], [theta_a, theta_b, 0.0], [1.0, 0.0, 0.0]])


def delay_closed_loop(theta_a: float, theta_b: float, b: float, k: FloatArray, dt: float,
                      delay: int) -> FloatArray:
    """Discrete closed loop of one link at sample time dt with ``delay`` cycles of input delay.

    Plant [q, qd] discretised exactly with a zero-order hold; integrator xi_{k+1} = xi_k + dt q_k;
    u_k = K [q_k, qd_k, xi_k] is applied over [t_{k+delay}, t_{k+delay+1}). State
    [q, qd, xi, u_{k-1}, ..., u_{k-delay}].
    """
    m = np.zeros((3, 3))
    m[:2, :2] = [[0.0, 1.0], [theta_a, theta_b]]
    m[1, 2] = b
    e = expm(m * dt)
    ad, bd = e[:2, :2], e[:2, 2]
    n = 3 + delay
    f = np.zeros((n, n))
    f[:2, :2] = ad
    f[2, 0] = dt
    f[2, 2] = 1.0
    if delay == 0:
        f[:2, :3] += np.outer(bd, k)
    else:
        f[:2, n - 1] = bd  # the oldest buffered input acts now
        f[3, :3] = k  # newest input
        for j in range(4, n):
            f[j, j - 1] = 1.0
    return f


def region_violation(poles: NDArray[np.complex128], loop: LoopSpec) -> str | None:
    """Name of the first region constraint the poles violate, or None."""
    re, im = poles.real, np.abs(poles.imag)
    a, vmax = loop.alpha, loop.max_pole_speed
    if np.any(re > -a * (1.0 - _EPS)):
        return "decay"
    if np.any(re < -vmax * (1.0 + _EPS)):
        return "max_speed"
    if np.any(im > -re * math.tan(math.radians(loop.cone_deg)) * (1.0 + _EPS) + 1e-12):
        return "cone"
    return None


@dataclass(frozen=True)
class _Point:
    name: str
    theta: float
    poles: NDArray[np.complex128]
    radius: float
    shift: float


def _dominant_shift(poles_c: NDArray[np.complex128], poles_d: NDArray[np.complex128],
                    dt: float) -> float:
    """Max relative distance of the dominant continuous poles to their nearest discrete pole.

    Dominant: |Re s| within a factor 10 of the slowest. Discrete poles map back by s = log(z)/dt.
    """
    s_d = np.log(poles_d.astype(np.complex128)) / dt
    slow = float(np.min(np.abs(poles_c.real)))
    worst = 0.0
    for s in poles_c[np.abs(poles_c.real) <= 10.0 * slow]:
        worst = max(worst, float(np.min(np.abs(s_d - s)) / abs(s)))
    return worst


def _describe(loop: LoopSpec, check: str, tol: float) -> str:
    return {
        "decay": f"decay Re(s) <= -{loop.alpha:.6g} rad/s",
        "max_speed": f"maximum pole speed {loop.max_pole_speed:.6g} rad/s",
        "cone": f"damping cone {loop.cone_deg:.6g} deg",
        "discrete": "discrete stability with the fieldbus delay",
        "dominant": f"dominant poles within {tol:.0%} in discrete time",
        "slow": f"observer slowest pole <= {1 + OBSERVER_SLOW_TOL:.2f} alpha",
    }[check]


def _report(design: str, link: int, pts: list[_Point], loop: LoopSpec,
            summary: str | None = None, *, slow_check: bool = False,
            tol: float = DOMINANT_TOL) -> list[RegionReport]:
    """Check every point against the region and make one report per point (plus the grid)."""
    for pt in pts:
        check = region_violation(pt.poles, loop)
        if check is None and not pt.radius < 1.0:
            check = "discrete"
        if check is None and not pt.shift <= tol:
            check = "dominant"
        if check is None and slow_check and not (
                float(np.min(-pt.poles.real)) <= loop.alpha * (1.0 + OBSERVER_SLOW_TOL)):
            check = "slow"
        if check is not None:
            raise VerificationError(
                f"{design} link {link}, vertex {pt.name} (theta = {pt.theta:.6g}): "
                f"{_describe(loop, check, tol)} not met; poles {np.round(pt.poles, 4).tolist()}, "
                f"discrete radius {pt.radius:.6f}, dominant shift {pt.shift:.2%}",
                design=design, link=link, vertex=pt.name, constraint=check)

    def rep(name: str, theta: float, group: list[_Point]) -> RegionReport:
        poles = group[0].poles
        slow = min(float(np.min(-p.poles.real)) for p in group)
        fast = max(float(np.max(-p.poles.real)) for p in group)
        cone = max(float(np.max(np.degrees(np.arctan2(np.abs(p.poles.imag), -p.poles.real))))
                   for p in group)
        order = np.argsort(-poles.real)  # slowest first
        return RegionReport(design, link, name, theta,
                            tuple(float(x) for x in poles.real[order]),
                            tuple(float(x) for x in poles.imag[order]),
                            slow, fast, cone, max(p.radius for p in group),
                            max(p.shift for p in group))

    vertices = [p for p in pts if not p.name.startswith("grid")]
    grid = [p for p in pts if p.name.startswith("grid")]
    out = [rep(p.name, p.theta, [p]) for p in vertices]
    if grid:
        worst = min(grid, key=lambda p: float(np.min(-p.poles.real)))
        out.append(rep(summary or f"grid ({len(grid)})", math.nan, [worst] + grid))
    return out


def uncertain_vertices(cm: ControlModel, link: int, unc: Uncertainty) -> list[
        tuple[str, float, float, float, float]]:
    """Controller vertices of ``link`` as (name, theta, theta_a, theta_b, b), the model's first
    (in the order of the thesis' polytope), each followed, when ``unc`` is not nominal, by
    every combination of its ends (inertia x viscous, x gravity on link 2)."""
    b = cm.b[link - 1]
    if link == 1:
        base = [("theta1_min", cm.theta1_min, 0.0, cm.theta1_min),
                ("theta1_max", cm.theta1_max, 0.0, cm.theta1_max)]
    elif link == 2:
        th = (cm.theta2_neg[0], cm.theta2_neg[1], cm.theta2_pos[0], cm.theta2_pos[1])
        names = ("neg.theta_min", "neg.theta_max", "pos.theta_min", "pos.theta_max")
        base = [(n, t, t, cm.theta3) for n, t in zip(names, th, strict=True)]
    else:
        base = [("lti", math.nan, 0.0, cm.theta_link3)]
    if not unc.widens(link):
        return [(n, t, ta, tb, b) for n, t, ta, tb in base]
    visc = -b * cm.f_v  # the viscous part of theta_b at the model
    grav = unc.gravity if link == 2 else (1.0,)
    out = []
    for n, t, ta, tb in base:
        for s in unc.inertia:
            for v in unc.viscous:
                for g in grav:
                    out.append((f"{n} (J x{s:g}, f_v x{v:g}" + (f", g x{g:g})" if link == 2
                                                               else ")"),
                                t, ta * g, tb - visc + visc * v / s, b / s))
    return out


def controller_grid(cm: ControlModel, n: int = GRID) -> FloatArray:
    """q2 grid for link 2: both regions, the clamp band and the region boundaries exactly."""
    c = cm.q2_clamp
    g = np.concatenate([np.linspace(-math.pi, math.pi, n), [-c, c, 0.0, -0.5 * c, 0.5 * c]])
    return np.asarray(np.unique(g), dtype=np.float64)


def _controller_points(cm: ControlModel, ctrl: ControllerGains, spec: DesignSpec,
                       link: int) -> list[_Point]:
    dt, d = spec.sample_time, spec.delay_cycles
    b = cm.b[link - 1]
    # name, theta, ta, tb, b, K
    pts: list[tuple[str, float, float, float, float, FloatArray]] = []
    verts = uncertain_vertices(cm, link, spec.uncertainty)
    if link == 1:
        pts += [(n, t, ta, tb, bi, ctrl.k1) for n, t, ta, tb, bi in verts]
        for th in np.linspace(cm.theta1_min, cm.theta1_max, 41):
            pts.append(("grid", float(th), 0.0, float(th), b, ctrl.k1))
    elif link == 2:
        gains = {"neg.theta_min": ctrl.neg.k_min, "neg.theta_max": ctrl.neg.k_max,
                 "pos.theta_min": ctrl.pos.k_min, "pos.theta_max": ctrl.pos.k_max}
        pts += [(n, t, ta, tb, bi, gains[n.split(" ")[0]]) for n, t, ta, tb, bi in verts]
        for q2 in controller_grid(cm):
            th = cm.theta2(float(q2))  # the A(theta) that produced h ...
            pts.append(("grid", th, th, cm.theta3, b, ctrl.k2(float(q2))))  # ... and K(h)
    else:
        pts += [(n, t, ta, tb, bi, ctrl.k3) for n, t, ta, tb, bi in verts]
    mats = np.array([augmented(ta, tb) + np.outer([0.0, bi, 0.0], k)
                     for _, _, ta, tb, bi, k in pts])
    poles_all = _eig(mats)
    out = []
    for (name, th, ta, tb, bi, k), poles in zip(pts, poles_all, strict=True):
        f = delay_closed_loop(ta, tb, bi, k, dt, d)
        z = _eig(f)
        out.append(_Point(name, th, poles, float(np.max(np.abs(z))),
                          _dominant_shift(poles, z, dt)))
    return out


def _observer_points(obs: ObserverLink, plants: list[tuple[str, float, FloatArray]],
                     position_only: bool, dt: float) -> list[_Point]:
    """Error poles of A_true + L C at each plant matrix (the observer's own A must be one of
    them or the polytope's) and of the 1 kHz forward-Euler update I + dt (A + L C)."""
    lmat = (np.outer(obs.l_position, [1.0, 0.0]) if position_only else obs.l_full)
    out = []
    for name, th, a in plants:
        e = a + lmat
        poles = _eig(e)
        z = _eig(np.eye(2) + dt * e)
        out.append(_Point(name, th, poles, float(np.max(np.abs(z))), _dominant_shift(poles, z, dt)))
    return out


def _observer_plants(cm: ControlModel, link: int, model: str) -> list[tuple[str, float,
                                                                            FloatArray]]:
    def a(ta: float, tb: float) -> FloatArray:
        return np.array([[0.0, 1.0], [ta, tb]])

    if link == 1:
        out = [("theta1_min", cm.theta1_min, a(0.0, cm.theta1_min)),
               ("theta1_max", cm.theta1_max, a(0.0, cm.theta1_max)),
               ("theta1_mid", cm.theta1_mid, a(0.0, cm.theta1_mid))]
        out += [("grid", float(t), a(0.0, float(t)))
                for t in np.linspace(cm.theta1_min, cm.theta1_max, 41)]
        return out
    if link == 2 and model == "lpv-theta2":
        out = [("neg.theta_min", cm.theta2_neg[0], a(cm.theta2_neg[0], cm.theta3)),
               ("neg.theta_max", cm.theta2_neg[1], a(cm.theta2_neg[1], cm.theta3)),
               ("pos.theta_min", cm.theta2_pos[0], a(cm.theta2_pos[0], cm.theta3)),
               ("pos.theta_max", cm.theta2_pos[1], a(cm.theta2_pos[1], cm.theta3))]
        out += [("grid", th, a(th, cm.theta3))
                for th in (cm.theta2(float(q)) for q in controller_grid(cm))]
        return out
    if link == 2:
        return [("lti", math.nan, a(0.0, cm.theta3))]
    return [("lti", math.nan, a(0.0, cm.theta_link3))]


def verify_all(cm: ControlModel, spec: DesignSpec, ctrl: ControllerGains,
               obs: ObserverGains) -> tuple[RegionReport, ...]:
    """Every check of the module docstring; returns the per-vertex reports (grids summarised).

    Raises :class:`VerificationError` on the first failed check, naming it.
    """
    reports: list[RegionReport] = []
    for link in (1, 2, 3):
        pts = _controller_points(cm, ctrl, spec, link)
        reports += _report("controller", link, pts, spec.controller[link - 1],
                           "grid q2" if link == 2 else "grid theta1",
                           tol=spec.dominant_tolerance)
    for group, position_only in (("observer_full", False), ("observer_position", True)):
        for link in (1, 2, 3):
            o = obs.link(link)
            pts = _observer_points(o, _observer_plants(cm, link, o.model), position_only,
                                   spec.sample_time)
            reports += _report(group, link, pts, spec.group(group)[link - 1],
                               "grid theta1" if link == 1 else None, slow_check=True)
    if obs.link2_polytope is not None:
        o = obs.link2_polytope
        for group, position_only, loop in (
                ("polytope_full", False, spec.observer_full[1]),
                ("polytope_position", True,
                 LoopSpec(spec.observer_position[1].settling_time, spec.link2_polytope_cone_deg,
                          spec.observer_position[1].max_pole_speed))):
            pts = _observer_points(o, _observer_plants(cm, 2, o.model), position_only,
                                   spec.sample_time)
            reports += _report(group, 2, pts, loop, "grid q2")
    return tuple(reports)
