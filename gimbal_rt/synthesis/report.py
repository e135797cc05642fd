"""Human-readable tables of a set of gains and the pole regions they achieve.

Owns the text printed by ``gimbal-rt synth``. Must not solve or verify anything.
"""

from __future__ import annotations

import math

import numpy as np

from gimbal_rt.synthesis.gains import Gains, RegionReport
from gimbal_rt.synthesis.spec import DesignSpec, LoopSpec

__all__ = ["format_gains", "format_regions", "format_report"]


def _loop_for(spec: DesignSpec, r: RegionReport) -> LoopSpec:
    if r.design == "polytope_position":
        base = spec.observer_position[1]
        return LoopSpec(base.settling_time, spec.link2_polytope_cone_deg, base.max_pole_speed)
    if r.design == "polytope_full":
        return spec.observer_full[1]
    return spec.group(r.design)[r.link - 1]


def _poles(r: RegionReport) -> str:
    parts = []
    for re, im in zip(r.poles_re, r.poles_im, strict=True):
        if abs(im) < 1e-9 * max(1.0, abs(re)):
            parts.append(f"{re:.4g}")
        elif im > 0:
            parts.append(f"{re:.4g}±{im:.3g}j")
    return ", ".join(parts)


def format_regions(g: Gains) -> str:
    """One line per design, link and vertex (grids summarised by their worst point)."""
    spec = g.spec
    head = (f"{'design':<18} {'link':>4} {'vertex':<14} {'theta':>9} {'alpha':>7} "
            f"{'slowest':>8} {'fastest':>8} {'cone':>6} {'|z|max':>8} {'shift':>6}  poles (1/s)")
    lines = [head, "-" * len(head)]
    last = None
    for r in g.regions:
        if last is not None and (r.design, r.link) != last:
            lines.append("")
        last = (r.design, r.link)
        loop = _loop_for(spec, r)
        theta = "" if math.isnan(r.theta) else f"{r.theta:9.3f}"
        lines.append(
            f"{r.design:<18} {r.link:>4} {r.vertex:<14} {theta:>9} {loop.alpha:7.4f} "
            f"{r.slowest:8.4f} {r.fastest:8.2f} {r.cone_deg:6.2f} {r.discrete_radius:8.6f} "
            f"{r.dominant_shift:6.2%}  {_poles(r)}")
    return "\n".join(lines)


def _k(v: np.ndarray) -> str:
    return f"kp {-v[0]:10.5g}  kd {-v[1]:10.5g}  ki {-v[2]:10.5g}"


def format_gains(g: Gains) -> str:
    c = g.controller
    lines = ["Controllers  u = K [q, qd, xi], xi' = q - r, K = [-kp, -kd, -ki]  (Eq 3.13-3.14)",
             f"  link 1  robust over theta1      {_k(c.k1)}"]
    for name, reg in (("neg", c.neg), ("pos", c.pos)):
        lines.append(f"  link 2  {name} theta2 = {reg.theta_min:9.3f}  {_k(reg.k_min)}")
        lines.append(f"  link 2  {name} theta2 = {reg.theta_max:9.3f}  {_k(reg.k_max)}")
    lines.append(f"  link 3  LTI                     {_k(c.k3)}")
    lines.append(f"  (link 2 scheduled by Eq 3.23-3.24 on theta2(q2), |q2| clamped at "
                 f"{c.q2_clamp})")
    lines.append("")
    lines.append("Observers  xhat' = A xhat + B u - L (y - C xhat), error A + L C  (Eq 5.19)")
    obs = [(f"link {i}", g.observer.link(i)) for i in (1, 2, 3)]
    if g.observer.link2_polytope is not None:
        obs.append(("link 2 (thesis polytope, not used)", g.observer.link2_polytope))
    for name, o in obs:
        lf = np.round(o.l_full, 5).tolist()
        lp = np.round(o.l_position, 5).tolist()
        grav = ", gravity as known input" if o.gravity_input else ""
        lines.append(f"  {name}: model {o.model}{grav}")
        lines.append(f"      L (C = I) = {lf}   L (C = [1 0]) = {lp}")
    return "\n".join(lines)


def format_report(g: Gains) -> str:
    s = g.spec
    head = (f"gimbal-rt synth: model {g.params_hash}, sample time {s.sample_time * 1e3:g} ms, "
            f"{s.delay_cycles} cycle(s) of fieldbus delay in the discrete check")
    return "\n\n".join([head, format_gains(g),
                        "Pole regions (continuous; |z|max and shift: discrete, delay included)",
                        format_regions(g)])
