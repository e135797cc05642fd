"""The identification regressor: Y(q, qd, qdd) theta equals the model's own dynamics, its
generated code is a fresh derivation, and the base parameters carry everything Y sees."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimbal_rt.model import default_params, derive
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model import regressor as rg
from gimbal_rt.model.params import FrictionParams, GimbalParams, LinkParams, with_friction


def _rich_plant() -> GimbalParams:
    """Every standard parameter non-zero (centres of mass off every axis), per-axis viscous
    and Coulomb friction with static = Coulomb (no Stribeck hump: the regressor's friction)."""
    p = default_params()
    links = []
    for i, link in enumerate(p.links):
        c = (link.com[0] + 0.011 * (i + 1), link.com[1] - 0.007 * (i + 1), link.com[2] + 0.004)
        links.append(LinkParams(link.mass * (1.0 + 0.1 * i), c, link.ixx, link.iyy, link.izz,
                                link.ixz + 1e-5))
    rigid = replace(p, link1=links[0], link2=links[1], link3=links[2])
    fric = FrictionParams((0.9, 1.1, 0.7), (0.05, 0.08, 0.03), (0.05, 0.08, 0.03),
                          (0.01, 0.01, 0.01))
    return with_friction(rigid, fric)


def _model_torque(p: GimbalParams, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
                  ) -> np.ndarray:
    """M(q) qdd + C(q, qd) qd + g(q) + friction from gimbal_rt.model.dynamics' functions."""
    return (dyn.mass_matrix(q, p) @ qdd + dyn.coriolis_matrix(q, qd, p) @ qd
            + dyn.gravity_torque(q, p) + np.array(dyn.friction_torque(qd, p)))


def test_regressor_times_parameters_is_the_model() -> None:
    rng = np.random.default_rng(2026)
    for p in (default_params(), _rich_plant()):
        q = rng.uniform(-np.pi, np.pi, (1000, 3))
        qd = rng.normal(0.0, 2.0, (1000, 3))
        qdd = rng.normal(0.0, 30.0, (1000, 3))
        tau = rg.regressor(q, qd, qdd, p.gravity) @ rg.parameters(p)
        for k in range(1000):
            ref = _model_torque(p, q[k], qd[k], qdd[k])
            assert np.linalg.norm(tau[k] - ref) <= 1e-9 * np.linalg.norm(ref), k


def test_generated_regressor_equals_fresh_derivation() -> None:
    assert derive.REGRESSOR.read_text() == derive.generate_regressor()


def test_base_parameters_carry_the_whole_regressor() -> None:
    """On states the grouping never saw: Y theta = Y_b (E theta) for any theta, and Y_b has
    full column rank (every base parameter is seen)."""
    base = rg.base_map()
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (300, 3))
    qd = rng.normal(0.0, 1.0, (300, 3))
    qdd = rng.normal(0.0, 10.0, (300, 3))
    y = rg.regressor(q, qd, qdd, 9.81)
    yb = base.columns(y)
    for _ in range(5):
        theta = rng.normal(0.0, 1.0, rg.N_PARAMS)
        full = y @ theta
        assert np.allclose(yb @ base.base(theta), full, rtol=0.0,
                           atol=1e-9 * np.max(np.abs(full)))
    flat = yb.reshape(-1, base.size)
    s = np.linalg.svd(flat / np.linalg.norm(flat, axis=0), compute_uv=False)
    assert s[-1] / s[0] > 1e-6
    # 27 standard parameters minus what joint 1's vertical axis and the common origin hide,
    # plus 6 friction terms; a parameter dropped is one the model never uses
    assert base.size < rg.N_PARAMS
    assert len(rg.NAMES) == rg.N_PARAMS == 33
