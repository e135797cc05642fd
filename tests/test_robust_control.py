"""The robust default controller (issue 21) on plants that are not its model, its design spec,
and the feed-forward's friction.

Closed-loop runs: Table 4.2 busless (``--bus none``), lockstep, on the three fixed plants of
the family (tests/data/plant-*.toml), with the product's default (scenarios/table-4-2.toml: LPV
+ feed-forward on gimbal_rt/data/robust-gains.toml) and the drives' own CSP cascade
(table-4-2-drive-pid.toml). Shortened to the first 12 s (the first move, arriving at 10 s, and
2 s at rest) to keep `make test` short; the whole 50 s on 50+ plants is `make bench`
(tests/bench/test_robustness_bench.py).
"""

from __future__ import annotations

import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.model import control_model
from gimbal_rt.model.dynamics import coriolis_matrix, friction_torque, gravity_torque, mass_matrix
from gimbal_rt.model.params import GimbalParams, default_params, load_params
from gimbal_rt.planner.feedforward import V_EPS, FeedForward
from gimbal_rt.synthesis.gains import load_gains
from gimbal_rt.synthesis.lmi import Region, Vertex, synthesize_state_feedback
from gimbal_rt.synthesis.spec import SpecError, load_spec, spec_from_dict, spec_to_dict
from gimbal_rt.synthesis.verify import augmented, uncertain_vertices

sys.path.insert(0, str(Path(__file__).resolve().parent / "bench"))
from robust import Plant, run_plant  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "gimbal_rt" / "data"
PLANTS = ROOT / "tests" / "data"
DURATION = 12.0

# Measured (12 s, pointing RMS deg), LPV + FF / drive-pid: heavy 0.00155 / 0.102, light
# 0.00136 / 0.060, sticky 0.00188 / 0.092. Bounds at about 2x (LPV) and half (drive-pid).
LPV_BOUND = {"heavy": 0.003, "light": 0.003, "sticky": 0.004}
PID_FLOOR = {"heavy": 0.05, "light": 0.03, "sticky": 0.045}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["heavy", "light", "sticky"])
def test_robust_default_beats_the_drive_cascade_on_a_plant_of_the_family(name: str) -> None:
    plant = Plant(name, load_params(PLANTS / f"plant-{name}.toml"))
    lpv = run_plant(plant, "lpv-ff", duration=DURATION)
    pid = run_plant(plant, "drive-pid", duration=DURATION)
    assert lpv.rms_deg <= LPV_BOUND[name], lpv
    # the cascade is the baseline, not under test: it must stay what it is (else the
    # comparison below would be against something else)
    assert pid.rms_deg >= PID_FLOOR[name], pid
    assert lpv.rms_deg <= 0.5 * pid.rms_deg, (lpv, pid)


def test_shipped_robust_gains_are_the_shipped_spec_and_hold_on_the_box() -> None:
    """The gains file's spec is robust-spec.toml's; at every corner of the spec's box the
    continuous closed loop [q, qd, xi] (Eq 3.13-3.14, computed here from the gains and the
    model's numbers) has every pole left of -alpha."""
    g = load_gains(DATA / "robust-gains.toml", default_params())
    spec = load_spec(DATA / "robust-spec.toml")
    assert spec_to_dict(g.spec) == spec_to_dict(spec)
    cm = control_model(default_params())
    u = spec.uncertainty
    fv = default_params().viscous
    for link in u.links:
        b0 = cm.b[link - 1]
        if link == 1:
            cases = [(0.0, th, g.controller.k1) for th in (cm.theta1_min, cm.theta1_max)]
        else:
            r = g.controller
            cases = [(t, cm.theta3, k) for t, k in ((r.neg.theta_min, r.neg.k_min),
                                                   (r.neg.theta_max, r.neg.k_max),
                                                   (r.pos.theta_min, r.pos.k_min),
                                                   (r.pos.theta_max, r.pos.k_max))]
        alpha = 4.0 / spec.controller[link - 1].settling_time
        for ta, tb, k in cases:
            for s in u.inertia:
                for v in u.viscous:
                    for gr in (u.gravity if link == 2 else (1.0,)):
                        b = b0 / s
                        tb_true = tb + b0 * fv - b * fv * v  # the viscous part rescaled
                        a = np.array([[0.0, 1.0, 0.0], [ta * gr, tb_true, 0.0],
                                      [1.0, 0.0, 0.0]])
                        poles = np.linalg.eigvals(a + np.outer([0.0, b, 0.0], k))
                        assert poles.real.max() < -alpha * 0.999, (link, s, v, gr, poles)


def test_uncertainty_spec_is_validated_with_the_key_named() -> None:
    base = {"uncertainty": {"inertia": [0.75, 1.25]}}
    assert spec_from_dict(base).uncertainty.inertia == (0.75, 1.25)
    for bad, key in (({"inertia": [1.2, 1.5]}, "uncertainty.inertia"),
                     ({"viscous": [0.3]}, "uncertainty.viscous"),
                     ({"gravity": "wide"}, "uncertainty.gravity"),
                     ({"links": [4]}, "uncertainty.links"),
                     ({"mass": [0.9, 1.1]}, "uncertainty: unknown key")):
        with pytest.raises(SpecError, match=key):
            spec_from_dict({"uncertainty": bad})
    with pytest.raises(SpecError, match="dominant_tolerance"):
        spec_from_dict({"dominant_tolerance": 0.0})
    # the thesis' spec round-trips without the new keys, so its gains file is unchanged
    thesis = tomllib.loads((DATA / "gains.toml").read_text())["spec"]
    assert "uncertainty" not in thesis and "dominant_tolerance" not in thesis
    assert spec_to_dict(spec_from_dict(thesis)) == thesis


def _reference_ff(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                  p: GimbalParams) -> np.ndarray:
    """Eq 2.4 from the model's matrices and the plant's own friction curve (independent of
    FeedForward's generated-scalar path)."""
    out: np.ndarray = (mass_matrix(q, p) @ qdd + coriolis_matrix(q, qd, p) @ qd
                       + np.array(friction_torque(qd, p)) + gravity_torque(q, p))
    return out


def test_feedforward_friction_is_the_models_away_from_rest_and_zero_at_rest() -> None:
    sticky = load_params(PLANTS / "plant-sticky.toml")
    assert sticky.friction is not None and max(sticky.friction.coulomb) > 0.0
    q = np.array([0.3, -0.7, 1.1])
    qdd = np.array([0.2, -0.1, 0.4])
    out = np.zeros(3)
    for params in (default_params(), sticky):
        ff = FeedForward(params)
        # moving (|qd| >= 10 v_eps: tanh within 1e-8 of sign): the plant's friction exactly
        qd = np.array([0.5, -0.1, 2.0])
        ff.compute(q, qd, qdd, out)
        np.testing.assert_allclose(out, _reference_ff(q, qd, qdd, params), rtol=1e-7, atol=1e-7)
    ff = FeedForward(sticky)
    # at rest: no friction torque at all (only B qdd + g)
    ff.compute(q, np.zeros(3), qdd, out)
    np.testing.assert_allclose(out, mass_matrix(q, sticky) @ qdd + gravity_torque(q, sticky),
                               atol=1e-12)
    # through zero: continuous, bounded slope (c + s) / v_eps, no step
    f = sticky.friction
    assert f is not None
    w = np.linspace(-3 * V_EPS, 3 * V_EPS, 601)
    t = np.array([ff.friction(float(x), 1) for x in w])
    slope = (f.static[1] / V_EPS + f.viscous[1]) * 1.01
    assert np.max(np.abs(np.diff(t)) / (w[1] - w[0])) <= slope
    assert abs(ff.friction(0.0, 1)) == 0.0
    assert math.isclose(ff.friction(1e-9, 1), 0.0, abs_tol=1e-6)


def test_feedforward_v_eps_must_be_positive() -> None:
    with pytest.raises(ValueError, match="v_eps"):
        FeedForward(default_params(), v_eps=0.0)


def test_widened_link1_design_meets_its_region_at_every_corner() -> None:
    """Link 1 over the family's box (8 vertices, gains spanning 10-4000: the solve that needs
    the scaled-state retry): every corner's closed-loop poles, by numpy, in the region."""
    spec = load_spec(DATA / "robust-spec.toml")
    cm = control_model(default_params())
    rows = uncertain_vertices(cm, 1, spec.uncertainty)
    assert len(rows) == 8
    loop = spec.controller[0]
    b = np.array([[0.0], [cm.b[0]], [0.0]])
    verts = [Vertex(n, t, augmented(ta, tb), np.array([[0.0], [bi], [0.0]]))
             for n, t, ta, tb, bi in rows]
    res = synthesize_state_feedback(verts, b, Region(loop.alpha, loop.max_pole_speed,
                                                     loop.cone_deg),
                                    design="controller", link=1,
                                    scale=(1.0, loop.alpha, 1.0 / loop.alpha))
    k = res.gains[0].ravel()
    tan = math.tan(math.radians(loop.cone_deg))
    for _, _, ta, tb, bi in rows:
        poles = np.linalg.eigvals(augmented(ta, tb) + np.outer([0.0, bi, 0.0], k))
        assert poles.real.max() < -loop.alpha
        assert poles.real.min() > -loop.max_pole_speed
        assert np.all(np.abs(poles.imag) <= -poles.real * tan * (1 + 1e-9))
