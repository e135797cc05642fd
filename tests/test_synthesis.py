"""LMI designs: regions per link and vertex, observers slow on purpose, the delayed discrete
loop, infeasible specs. Real cvxpy + Clarabel, the real control model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gimbal_rt.model import control_model, default_params
from gimbal_rt.synthesis.design import synthesize
from gimbal_rt.synthesis.gains import Gains
from gimbal_rt.synthesis.lmi import (
    Region,
    SynthesisError,
    Vertex,
    recheck,
    region_lmis,
    synthesize_state_feedback,
)
from gimbal_rt.synthesis.spec import LoopSpec, default_spec, spec_from_dict
from gimbal_rt.synthesis.verify import (
    DOMINANT_TOL,
    VerificationError,
    augmented,
    delay_closed_loop,
)

CM = control_model()
SPEC = default_spec()


@pytest.fixture(scope="module")
def gains() -> Gains:
    return synthesize()


def in_region(poles: np.ndarray, loop: LoopSpec) -> bool:
    re, im = poles.real, np.abs(poles.imag)
    cone = math.tan(math.radians(loop.cone_deg))
    return bool(np.all(re <= -loop.alpha) and np.all(re >= -loop.max_pole_speed)
                and np.all(im <= -re * cone + 1e-12))


def closed_loop(ta: float, tb: float, b: float, k: np.ndarray) -> np.ndarray:
    return augmented(ta, tb) + np.outer([0.0, b, 0.0], k)


def test_spec_is_the_thesis_one_with_cone_on_every_link() -> None:
    assert [c.settling_time for c in SPEC.controller] == [3.0, 2.0, 1.5]
    assert [c.alpha for c in SPEC.controller] == pytest.approx([4 / 3, 2.0, 4 / 1.5])
    assert all(c.cone_deg == 5.0 for c in SPEC.controller)


def test_controller_poles_in_region_at_every_vertex(gains: Gains) -> None:
    c = gains.controller
    cases = [(0.0, CM.theta1_min, CM.b[0], c.k1, SPEC.controller[0]),
             (0.0, CM.theta1_max, CM.b[0], c.k1, SPEC.controller[0]),
             (c.neg.theta_min, CM.theta3, CM.b[1], c.neg.k_min, SPEC.controller[1]),
             (c.neg.theta_max, CM.theta3, CM.b[1], c.neg.k_max, SPEC.controller[1]),
             (c.pos.theta_min, CM.theta3, CM.b[1], c.pos.k_min, SPEC.controller[1]),
             (c.pos.theta_max, CM.theta3, CM.b[1], c.pos.k_max, SPEC.controller[1]),
             (0.0, CM.theta_link3, CM.b[2], c.k3, SPEC.controller[2])]
    for ta, tb, b, k, loop in cases:
        poles = np.linalg.eigvals(closed_loop(ta, tb, b, k))
        assert in_region(poles, loop), (ta, tb, poles)
        # I-PD signs (Eq 3.14): K = [-kp, -kd, -ki] with kp > -theta_a / b (stiffness), ki > 0.
        assert k[2] < 0.0
    # The link-2 vertices are the model's Table 3.2 bounds and the clamp is App. B.2's.
    assert (c.neg.theta_min, c.neg.theta_max) == CM.theta2_neg
    assert (c.pos.theta_min, c.pos.theta_max) == CM.theta2_pos
    assert c.q2_clamp == 0.1


def test_controller_on_dense_grids_through_the_scheduling_function(gains: Gains) -> None:
    c = gains.controller
    for th in np.linspace(CM.theta1_min, CM.theta1_max, 25):
        assert in_region(np.linalg.eigvals(closed_loop(0.0, th, CM.b[0], c.k1)), SPEC.controller[0])
    worst = math.inf
    for q2 in np.linspace(-math.pi, math.pi, 1001):
        th = CM.theta2(float(q2))  # the A(theta) that produced h, and K(h) from it
        poles = np.linalg.eigvals(closed_loop(th, CM.theta3, CM.b[1], c.k2(float(q2))))
        assert in_region(poles, SPEC.controller[1]), (q2, poles)
        worst = min(worst, float(np.min(-poles.real)))
    assert worst >= SPEC.controller[1].alpha


def test_every_lmi_is_rechecked_with_margin() -> None:
    vs = [Vertex("theta1_min", CM.theta1_min, augmented(0.0, CM.theta1_min)),
          Vertex("theta1_max", CM.theta1_max, augmented(0.0, CM.theta1_max))]
    b = np.array([[0.0], [CM.b[0]], [0.0]])
    region = Region(4 / 3, 1500.0, 5.0)
    res = synthesize_state_feedback(vs, b, region, design="controller", link=1)
    assert set(res.worst) == {(v, c) for v in ("theta1_min", "theta1_max")
                              for c in ("decay", "max_speed", "cone")}
    assert max(res.worst.values()) < 0.0
    assert np.linalg.eigvalsh(res.p).min() >= 1.0 - 1e-6  # P >= I normalisation
    w = res.gains[0] @ res.p
    again = recheck(vs, b, region, res.p, [w], lambda i: 0)
    assert again == pytest.approx(res.worst, rel=1e-6, abs=1e-9)
    # A slower region that the same gain cannot meet is caught by the same re-check.
    stricter = recheck(vs, b, Region(3.0, 1500.0, 5.0), res.p, [w], lambda i: 0)
    assert max(stricter[(v, "decay")] for v in ("theta1_min", "theta1_max")) > 0.0


def test_region_lmis_are_symmetric() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 1))
    p, w = np.eye(3), rng.normal(size=(1, 3))
    for f in region_lmis(a, b, p, w, Region(1.0, 10.0, 5.0)).values():
        assert np.array_equal(f, f.T)


def test_observers_are_slow_on_purpose(gains: Gains) -> None:
    """Slowest error pole within [alpha, 1.2 alpha] at every vertex (thesis Fig 5.10)."""
    def plants(link: int) -> list[np.ndarray]:
        if link == 1:
            return [np.array([[0.0, 1.0], [0.0, t]])
                    for t in (CM.theta1_min, CM.theta1_mid, CM.theta1_max)]
        return [gains.observer.link(link).a]

    for link in (1, 2, 3):
        o = gains.observer.link(link)
        for position_only, loop in ((False, SPEC.observer_full[link - 1]),
                                    (True, SPEC.observer_position[link - 1])):
            lmat = np.outer(o.l_position, [1.0, 0.0]) if position_only else o.l_full
            for a in plants(link):
                poles = np.linalg.eigvals(a + lmat)
                assert in_region(poles, loop)
                slowest = float(np.min(-poles.real))
                assert loop.alpha <= slowest <= 1.2 * loop.alpha, (link, position_only, poles)
    # t_s = 2.5 s position observers: 1.6 rad/s, as the minimum-gain trial said.
    assert float(np.min(-np.linalg.eigvals(gains.observer.link3.error_matrix(True)).real)) \
        == pytest.approx(1.6, rel=0.01)


def test_observer_models_recorded(gains: Gains) -> None:
    o = gains.observer
    assert (o.link1.model, o.link2.model, o.link3.model) == ("theta1-mid", "gravity-input", "lti")
    assert o.link2.gravity_input and not o.link1.gravity_input and not o.link3.gravity_input
    assert o.link1.a[1, 1] == pytest.approx(CM.theta1_mid)  # Eq 5.18
    np.testing.assert_allclose(o.link2.a, [[0.0, 1.0], [0.0, CM.theta3]])
    assert o.link2.b == CM.b[1]


def test_thesis_polytope_observer_cannot_be_slow_everywhere(gains: Gains) -> None:
    """One robust L over the whole theta2 polytope (Section 5.3, 45 deg cone): it meets its
    region, but at some vertex its slowest error pole is many times alpha, which is why the
    default link-2 observer takes gravity as a known input."""
    poly = gains.observer.link2_polytope
    assert poly is not None and poly.model == "lpv-theta2"
    loop = LoopSpec(2.5, SPEC.link2_polytope_cone_deg, 1500.0)
    slowest = []
    for th in (*CM.theta2_neg, *CM.theta2_pos):
        a = np.array([[0.0, 1.0], [th, CM.theta3]])
        poles = np.linalg.eigvals(a + np.outer(poly.l_position, [1.0, 0.0]))
        assert in_region(poles, loop)
        slowest.append(float(np.min(-poles.real)))
    assert max(slowest) > 5.0 * loop.alpha


def test_delay_closed_loop_model() -> None:
    # Without delay and with a tiny step, the discrete poles are exp(s dt) of the continuous ones
    # (the forward-Euler integrator's error is O(dt)).
    k = np.array([-8.0, -0.5, -10.0])
    s = np.linalg.eigvals(closed_loop(0.0, -10.0, 10.0, k))
    z = np.linalg.eigvals(delay_closed_loop(0.0, -10.0, 10.0, k, 1e-5, 0))
    np.testing.assert_allclose(np.sort(np.log(z).real / 1e-5), np.sort(s.real), rtol=1e-3)
    # One cycle of delay adds one pole and can destabilise a loop that is stable without it:
    # a stiff gain at 1 kHz (continuous poles fine, Nyquist-side pole from the delay unstable).
    kk = np.array([-4000.0, -20.0, -100.0])
    assert np.all(np.linalg.eigvals(closed_loop(0.0, -536.25, 536.25, kk)).real < 0)
    z0 = np.linalg.eigvals(delay_closed_loop(0.0, -536.25, 536.25, kk, 1e-3, 0))
    z1 = np.linalg.eigvals(delay_closed_loop(0.0, -536.25, 536.25, kk, 1e-3, 1))
    assert z1.size == z0.size + 1
    assert np.max(np.abs(z1)) > 1.0


def test_discrete_delayed_loop_keeps_the_continuous_poles(gains: Gains) -> None:
    for r in gains.regions:
        assert r.discrete_radius < 1.0, r
        assert r.dominant_shift <= DOMINANT_TOL, r
    ctrl = [r for r in gains.regions if r.design == "controller"]
    assert {r.vertex for r in ctrl} >= {"theta1_min", "theta1_max", "neg.theta_min",
                                        "neg.theta_max", "pos.theta_min", "pos.theta_max", "lti",
                                        "grid q2"}
    # The delayed loop's slowest pole is within 1 % of the continuous design's at every vertex.
    c = gains.controller
    for ta, tb, b, k in ((0.0, CM.theta1_max, CM.b[0], c.k1),
                         (c.neg.theta_max, CM.theta3, CM.b[1], c.neg.k_max),
                         (0.0, CM.theta_link3, CM.b[2], c.k3)):
        s = float(np.max(np.linalg.eigvals(closed_loop(ta, tb, b, k)).real))
        z = np.linalg.eigvals(delay_closed_loop(ta, tb, b, k, 1e-3, 1))
        sd = float(np.max(np.log(z.astype(complex)).real)) / 1e-3
        assert sd == pytest.approx(s, rel=0.01)


def test_min_speed_above_max_speed_names_link_vertex_constraint() -> None:
    spec = spec_from_dict({"controller": {"link3": {"settling_time": 0.001}}})
    with pytest.raises(SynthesisError) as err:
        synthesize(spec=spec)
    e = err.value
    assert (e.design, e.link, e.vertex) == ("controller", 3, "lti")
    assert "decay" in e.constraint and "max_speed" in e.constraint
    assert "link 3" in str(e) and "4000" in str(e) and "1500" in str(e)


def test_solver_infeasible_spec_is_diagnosed() -> None:
    """A strip 40..41 rad/s that one robust K cannot meet at both theta1 vertices."""
    spec = spec_from_dict({"controller": {"link1": {"settling_time": 0.1,
                                                    "max_pole_speed": 41.0}}})
    with pytest.raises(SynthesisError) as err:
        synthesize(spec=spec)
    e = err.value
    assert e.link == 1 and e.design == "controller"
    assert e.vertex in ("theta1_min", "theta1_max")
    assert e.constraint in ("decay", "max_speed", "cone")
    assert "infeasible" in str(e) and "vertex theta1_" in str(e)


def test_fragile_design_fails_the_discrete_check() -> None:
    """Three poles crowded in 8..20 rad/s on link 2 survive in continuous time only."""
    spec = spec_from_dict({"controller": {"link2": {"settling_time": 0.5,
                                                    "max_pole_speed": 20.0}}})
    with pytest.raises(VerificationError) as err:
        synthesize(spec=spec)
    assert err.value.link == 2 and err.value.constraint == "dominant"


def test_changed_mass_gives_new_verified_gains(gains: Gains) -> None:
    p = default_params()
    heavier = dataclasses.replace(p, link2=dataclasses.replace(p.link2, mass=1.5 * p.link2.mass))
    g2 = synthesize(heavier)
    assert g2.params_hash == heavier.hash != gains.params_hash
    cm2 = control_model(heavier)
    assert cm2.theta2_pos[0] < CM.theta2_pos[0]  # more gravity, wider theta2 polytope
    assert g2.controller.pos.theta_min == cm2.theta2_pos[0]
    for q2 in np.linspace(-math.pi, math.pi, 101):
        th = cm2.theta2(float(q2))
        k = g2.controller.k2(float(q2))
        assert in_region(np.linalg.eigvals(closed_loop(th, cm2.theta3, cm2.b[1], k)),
                         SPEC.controller[1])
    assert not np.allclose(g2.controller.neg.k_max, gains.controller.neg.k_max, rtol=1e-3)


def test_pure_feasibility_returns_an_arbitrary_point(gains: Gains) -> None:
    """The thesis' Eq 5.34 LMIs without an objective: Clarabel lands far from SeDuMi."""
    from gimbal_rt.synthesis.compare import THESIS_GAINS, thesis_feasibility

    feas = thesis_feasibility()["link3 C=[1 0] (Eq 5.34)"]
    thesis = THESIS_GAINS["link3 C=[1 0] (Eq 5.34)"]
    assert abs(feas[0]) > 20 * abs(thesis[0])
    assert abs(gains.observer.link3.l_position[0]) < abs(thesis[0])  # least gain: slower still
