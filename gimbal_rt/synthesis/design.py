"""The gimbal's LMI designs: which polytope, which region and which gain structure per link.

Owns the mapping of the thesis' designs onto
:func:`gimbal_rt.synthesis.lmi.synthesize_state_feedback` and the assembly of a verified
:class:`~gimbal_rt.synthesis.gains.Gains`. Everything comes from
``control_model(params)``; nothing is copied from the thesis. Must not write files.

Controllers (thesis 3.3, Appendix B), on the I-PD augmented plant (Eq 3.13, 3.14):
- link 1: one robust K for both theta_1 vertices (Eq 3.15-3.17);
- link 2: hybrid gain scheduling: one shared P, a W_i per vertex of the two regions (sign of
  q2), K_i = W_i P^-1 (Eq 3.18-3.22); scheduled by Eq 3.23-3.24 (``ControllerGains.k2``);
- link 3: LTI (Eq 3.25-3.27).
Every link gets the decay, cone and maximum-speed LMIs (the thesis put the cone on link 2 only).
A spec's ``uncertainty`` multiplies each controller vertex by every combination of its ends
(:func:`uncertain_vertices`): input gain b_i / s for inertia factor s, viscous part of theta_b
scaled by v / s, link 2's theta_2 by the gravity factor; the Coriolis part of theta_b (b_i c_ii,
unchanged when the inertias scale together) is kept. Link 2's vertices of one scheduling gain
share that gain, so K(h) holds on every plant of the box whatever theta_2's true scale.

Observers (thesis 5.2-5.3, Appendix C) by duality (Eq 5.10-5.12): A -> A^T, B -> C^T, L = K^T,
so the error dynamics A + L C are the dual closed loop. For C = I and C = [1 0]:
- link 1: observer A at theta1_mid (Eq 5.18), L robust over both theta_1 vertices;
- link 2: gravity as a known input, A = [[0, 1], [0, theta3]] (LTI), so the error dynamics are
  exactly A + L C and can be as slow as links 1 and 3. The thesis' robust polytope version
  (one L over all four theta_2 vertices, 45 degree cone for C = [1 0], Section 5.3) is designed
  too, for comparison (``ObserverGains.link2_polytope``);
- link 3: LTI.
"""

from __future__ import annotations

import importlib.metadata
import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.model import ControlModel, control_model
from gimbal_rt.synthesis.gains import (
    ControllerGains,
    Gains,
    Link2Region,
    ObserverGains,
    ObserverLink,
    model_numbers,
)
from gimbal_rt.synthesis.lmi import Region, SynthesisError, Vertex, synthesize_state_feedback
from gimbal_rt.synthesis.spec import DesignSpec, LoopSpec, Uncertainty, default_spec
from gimbal_rt.synthesis.verify import augmented, uncertain_vertices, verify_all

if TYPE_CHECKING:
    from gimbal_rt.model import GimbalParams

__all__ = ["synthesize", "design_controllers", "design_observers", "observer_gain",
           "SynthesisError"]

FloatArray = NDArray[np.float64]
_C_FULL = np.eye(2)
_C_POS = np.array([[1.0, 0.0]])


def _region(loop: LoopSpec) -> Region:
    return Region(loop.alpha, loop.max_pole_speed, loop.cone_deg)


def _scale(loop: LoopSpec) -> tuple[float, float, float]:
    """[q, qd, xi] at a pole speed alpha: qd ~ alpha q, xi ~ q / alpha (the solver's retry)."""
    return (1.0, loop.alpha, 1.0 / loop.alpha)


def _b3(b: float) -> FloatArray:
    return np.array([[0.0], [b], [0.0]])


def _vertices(cm: ControlModel, link: int, unc: Uncertainty) -> tuple[list[Vertex], int]:
    """The LMI vertices of ``link`` and how many in a row share one of link 2's gains."""
    rows = uncertain_vertices(cm, link, unc)
    # link 2's rows come in 4 runs, one per scheduling vertex (links 1 and 3 have one gain)
    per_gain = len(rows) // 4 if link == 2 and unc.widens(2) else 1
    b = cm.b[link - 1]
    return [Vertex(n, t, augmented(ta, tb), None if bi == b else _b3(bi))
            for n, t, ta, tb, bi in rows], per_gain


def design_controllers(cm: ControlModel, spec: DesignSpec) -> ControllerGains:
    """The three I-PD state feedbacks (Appendix B, with the cone on every link)."""
    c1, c2, c3 = spec.controller
    unc = spec.uncertainty
    v1, _ = _vertices(cm, 1, unc)
    r1 = synthesize_state_feedback(v1, _b3(cm.b[0]), _region(c1), design="controller", link=1,
                                   scale=_scale(c1))
    th = (cm.theta2_neg[0], cm.theta2_neg[1], cm.theta2_pos[0], cm.theta2_pos[1])
    v2, per = _vertices(cm, 2, unc)
    r2 = synthesize_state_feedback(v2, _b3(cm.b[1]), _region(c2), gain_of=lambda i: i // per,
                                   design="controller", link=2, scale=_scale(c2))
    v3, _ = _vertices(cm, 3, unc)
    r3 = synthesize_state_feedback(v3, _b3(cm.b[2]), _region(c3), design="controller", link=3,
                                   scale=_scale(c3))
    k2 = [k.ravel() for k in r2.gains]
    return ControllerGains(
        k1=r1.gains[0].ravel(),
        neg=Link2Region(th[0], th[1], k2[0], k2[1]),
        pos=Link2Region(th[2], th[3], k2[2], k2[3]),
        q2_clamp=cm.q2_clamp,
        k3=r3.gains[0].ravel(),
        theta2=cm.theta2,
    )


def observer_gain(plants: list[tuple[str, float, FloatArray]], c: FloatArray, loop: LoopSpec,
                  *, design: str, link: int) -> FloatArray:
    """One robust L with every A_i + L C in the region, by duality (Eq 5.10-5.17).

    Solves the controller LMIs for (A_i^T, C^T) and returns L = K^T (n x p).
    """
    res = synthesize_state_feedback([Vertex(n, t, a.T) for n, t, a in plants], c.T,
                                    _region(loop), design=design, link=link)
    return np.asarray(res.gains[0].T, dtype=np.float64)


def _a(ta: float, tb: float) -> FloatArray:
    return np.array([[0.0, 1.0], [ta, tb]])


def design_observers(cm: ControlModel, spec: DesignSpec) -> ObserverGains:
    """Observers of links 1-3 for C = I and C = [1 0], and the link-2 polytope comparison."""
    full, pos = spec.observer_full, spec.observer_position
    out: list[ObserverLink] = []
    for link in (1, 2, 3):
        if link == 1:
            plants = [("theta1_min", cm.theta1_min, _a(0.0, cm.theta1_min)),
                      ("theta1_max", cm.theta1_max, _a(0.0, cm.theta1_max))]
            a_obs, model, grav = _a(0.0, cm.theta1_mid), "theta1-mid", False
        elif link == 2:
            a_obs, model, grav = _a(0.0, cm.theta3), "gravity-input", True
            plants = [("lti", math.nan, a_obs)]
        else:
            a_obs, model, grav = _a(0.0, cm.theta_link3), "lti", False
            plants = [("lti", math.nan, a_obs)]
        lf = observer_gain(plants, _C_FULL, full[link - 1], design="observer_full", link=link)
        lp = observer_gain(plants, _C_POS, pos[link - 1], design="observer_position", link=link)
        out.append(ObserverLink(model, a_obs, cm.b[link - 1], grav, lf, lp.ravel()))
    th = (cm.theta2_neg[0], cm.theta2_neg[1], cm.theta2_pos[0], cm.theta2_pos[1])
    names = ("neg.theta_min", "neg.theta_max", "pos.theta_min", "pos.theta_max")
    plants = [(n, t, _a(t, cm.theta3)) for n, t in zip(names, th, strict=True)]
    poly_pos = LoopSpec(pos[1].settling_time, spec.link2_polytope_cone_deg, pos[1].max_pole_speed)
    lf = observer_gain(plants, _C_FULL, full[1], design="polytope_full", link=2)
    lp = observer_gain(plants, _C_POS, poly_pos, design="polytope_position", link=2)
    # A[1, 0] of this observer is theta2(q2) evaluated in real time (Eq 5.26); stored as 0.
    poly = ObserverLink("lpv-theta2", _a(0.0, cm.theta3), cm.b[1], False, lf, lp.ravel())
    return ObserverGains(out[0], out[1], out[2], poly)


def _generator() -> str:
    def ver(name: str) -> str:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return "?"

    return f"gimbal_rt.synthesis (cvxpy {ver('cvxpy')}, clarabel {ver('clarabel')})"


def synthesize(params: GimbalParams | None = None, spec: DesignSpec | None = None) -> Gains:
    """All designs for ``params`` (default: shipped) and ``spec`` (default: the thesis'), verified.

    Raises :class:`SynthesisError` (or its subclass ``VerificationError``) naming the design,
    link, vertex and constraint that cannot be met.
    """
    cm = control_model(params)
    spec = spec or default_spec()
    ctrl = design_controllers(cm, spec)
    obs = design_observers(cm, spec)
    regions = verify_all(cm, spec, ctrl, obs)
    return Gains(spec, ctrl, obs, regions, cm.params_hash, _generator(), model_numbers(cm))
