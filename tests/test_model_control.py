"""The control-oriented model against the thesis (3.1-3.2, Tables 3.1-3.2) and against itself."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gimbal_rt.model import control_model, default_params, forward_dynamics
from gimbal_rt.model.control import (
    decoupled_dynamics,
    simplified_dynamics,
    theta1,
    theta2_raw,
    theta3,
)

THESIS = tomllib.loads(
    (Path(__file__).resolve().parents[2] / "shared/reference/thesis-values.toml").read_text()
) if (Path(__file__).resolve().parents[2] / "shared/reference/thesis-values.toml").exists() else {
    # The reference numbers, should the shared folder not be beside the checkout.
    "control_model": {
        "b": [10.75, 52.5, 536.25], "theta1_min": -11.2847, "theta1_max": -10.2153,
        "theta2_neg_min": -17.3492, "theta2_neg_max": 485.3176, "theta2_pos_min": -495.8560,
        "theta2_pos_max": 16.0752, "theta3": -52.5, "theta_link3": -536.25,
    }
}
REF = THESIS["control_model"]
CM = control_model()


def test_input_gains_within_1p5_percent_of_eq_3_7_3_9_3_12() -> None:
    np.testing.assert_allclose(CM.b, REF["b"], rtol=0.015)


def test_theta_bounds_within_2_percent_of_tables_3_1_3_2() -> None:
    got = [CM.theta1_min, CM.theta1_max, *CM.theta2_neg, *CM.theta2_pos, CM.theta3,
           CM.theta_link3]
    want = [REF["theta1_min"], REF["theta1_max"], REF["theta2_neg_min"], REF["theta2_neg_max"],
            REF["theta2_pos_min"], REF["theta2_pos_max"], REF["theta3"], REF["theta_link3"]]
    np.testing.assert_allclose(got, want, rtol=0.02)


def test_theta2_expression_of_eq_3_10() -> None:
    # Our g2 reproduces Eq 3.10 to 4 significant figures with the thesis' rounded b2 = 52.5;
    # with our own b2 (52.63, the exact mean) theta_2 is 0.25 % larger everywhere.
    assert 52.5 * CM.gravity_cos == pytest.approx(49.30495, rel=2e-4)
    assert 52.5 * CM.gravity_sin == pytest.approx(5.27769, rel=2e-4)
    for q2 in (-3.0, -1.0, -0.2, 0.15, 0.9, 2.5):
        ref = (-49.30495 * math.cos(q2) - 5.27769 * math.sin(q2)) / q2
        assert theta2_raw(q2) == pytest.approx(ref * CM.b[1] / 52.5, rel=1e-4)
        assert CM.theta2(q2) == pytest.approx(ref, rel=0.003)


def test_theta2_clamp_of_appendix_b2() -> None:
    assert CM.theta2(0.01) == CM.theta2(0.1) == pytest.approx(theta2_raw(0.1))
    assert CM.theta2(-0.05) == pytest.approx(theta2_raw(-0.1))
    assert CM.theta2(0.0) == CM.theta2(0.1)  # q2 = 0 counts as the positive region


def test_theta1_of_eq_3_8() -> None:
    # Eq 3.8, scaled from the thesis' b1 = 10.75 to ours. The thesis prints the constant qd2 term
    # as 0.00694; it must be 0.000694: c11 = 1/2 dB11/dq2 qd2 + ..., and a derivative of a
    # periodic function has zero mean over q2, which -0.0013887 cos^2 q2 + 0.000694 has and
    # + 0.00694 has not. With that digit restored the two agree to 1e-6.
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 3)
        qd = rng.uniform(-2 * math.pi, 2 * math.pi, 3)
        s2, c2, s3, c3 = math.sin(2 * q[1]), math.cos(q[1]), math.sin(2 * q[2]), math.cos(q[2])
        eq38 = (-10.75 + 0.081625 * qd[1] * s2 + 0.003251 * qd[1] * s2 * c3**2
                - 0.0013887 * qd[1] * c2**2 + 0.000694 * qd[1] + 0.003251 * qd[2] * s3 * c2**2)
        assert theta1(q, qd) == pytest.approx(eq38 * CM.b[0] / 10.75, abs=2e-4)


@given(st.tuples(*[st.floats(-math.pi, math.pi)] * 3),
       st.tuples(*[st.floats(-2 * math.pi, 2 * math.pi)] * 3))
def test_bounds_really_bound(q: tuple[float, ...], qd: tuple[float, ...]) -> None:
    qa, qda = np.array(q), np.array(qd)
    assert CM.theta1_min - 1e-9 <= theta1(qa, qda) <= CM.theta1_max + 1e-9
    assert CM.theta3_range[0] - 1e-9 <= theta3(qa, qda) <= CM.theta3_range[1] + 1e-9
    if q[1] >= 0.1:
        assert CM.theta2_pos[0] - 1e-9 <= theta2_raw(q[1]) <= CM.theta2_pos[1] + 1e-9
    elif q[1] <= -0.1:
        assert CM.theta2_neg[0] - 1e-9 <= theta2_raw(q[1]) <= CM.theta2_neg[1] + 1e-9


def test_bounds_are_attained_not_loose() -> None:
    # The extremes are reached at a qd vertex (affine in qd): sample densely and get within 0.1 %.
    best = -np.inf
    for q2 in np.linspace(-math.pi, math.pi, 73):
        for q3 in np.linspace(-math.pi, math.pi, 73):
            for s in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                qd = np.array([0.0, s[0], s[1]]) * 2 * math.pi
                best = max(best, theta1(np.array([0.0, q2, q3]), qd))
    assert best == pytest.approx(CM.theta1_max, rel=1e-3)


def test_link3_is_exactly_linear() -> None:
    assert CM.theta_link3 == pytest.approx(-CM.b[2] * CM.f_v, rel=1e-12)
    assert CM.b[2] == pytest.approx(1.0 / default_params().link3.izz, rel=1e-12)


def test_mass_of_link1_only_enters_b1() -> None:
    p = default_params()
    heavy = dataclasses.replace(p, link1=dataclasses.replace(p.link1, mass=2.492))
    other = control_model(heavy)
    assert other.b[0] < CM.b[0]
    assert other.b[1:] == CM.b[1:] and other.theta2_pos == CM.theta2_pos


def test_simplified_models_track_the_full_model() -> None:
    # Fig 3.1 / 3.4 in numbers: under a constant torque, link 2's velocity of the decoupled and
    # simplified models stays close to the full model's.
    from gimbal_rt.model.openloop import simulate

    tau = np.array([0.5, 1.3, 0.05])
    t, full = simulate(forward_dynamics, tau_fn=lambda _t: tau, duration=4.0)
    _, dec = simulate(decoupled_dynamics, tau_fn=lambda _t: tau, duration=4.0)
    _, sim = simulate(simplified_dynamics, tau_fn=lambda _t: tau, duration=4.0)
    scale = np.abs(full[:, 4]).max()
    assert scale > 0.5
    assert np.abs(dec[:, 4] - full[:, 4]).max() < 0.2 * scale
    assert np.abs(sim[:, 4] - full[:, 4]).max() < 0.2 * scale
