"""Planner configuration: defaults derived from the FHA-11C-50 and the model, validation."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from gimbal_rt.model import Plant, default_params, forward_dynamics
from gimbal_rt.planner import (
    DEFAULT_MAX_ACCELERATION,
    DEFAULT_MAX_VELOCITY,
    FeedForward,
    Planner,
    PlannerConfig,
    derive_accel_limits,
    feedforward_torque,
)


def test_default_limits_follow_from_actuator_and_inertias() -> None:
    assert DEFAULT_MAX_VELOCITY == pytest.approx((4 * math.pi,) * 3)  # 120 rpm
    derived = derive_accel_limits(grid=73)
    for default, d in zip(DEFAULT_MAX_ACCELERATION, derived, strict=True):
        # Rounded down, never above what 8.3 N m can give the worst-case inertia.
        assert 0.99 * d <= default <= d


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"sample_rate_hz": 3.0}, "sample_rate_hz"),       # does not divide 1 kHz
    ({"sample_rate_hz": 2000.0}, "sample_rate_hz"),    # faster than the cycle
    ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
    ({"dt": math.nan}, "dt"),
    ({"horizon_s": -1.0}, "horizon_s"),
    ({"max_velocity": (1.0, 0.0, 1.0)}, "max_velocity[1]"),
    ({"max_acceleration": (1.0, 1.0)}, "max_acceleration"),
    ({"joint_ranges": ((0.0, 1.0), (1.0, 0.0), (0.0, 1.0))}, "joint_ranges[1]"),
    ({"tilt_range": (-4.0, 0.0)}, "tilt_range"),
    ({"blend_s": -1.0}, "blend_s"),
    ({"target_min_norm": 10.0, "target_max_norm": 1.0}, "target_min_norm"),
])
def test_bad_config_is_refused_naming_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=re.escape(f"PlannerConfig.{field}")):
        PlannerConfig(**kwargs)  # type: ignore[arg-type]


def test_from_mapping_rejects_unknown_keys_and_accepts_toml_lists() -> None:
    with pytest.raises(ValueError, match="unknown key.*rate"):
        PlannerConfig.from_mapping({"rate": 5})
    cfg = PlannerConfig.from_mapping({"sample_rate_hz": 5,
                                      "joint_ranges": [[-4, 4], [-2, 2], [-3.5, 3.5]]})
    assert cfg.hold_cycles == 200 and cfg.joint_ranges[0] == (-4.0, 4.0)
    with pytest.raises(ValueError, match=r"^planner\.tilt_range: "):
        PlannerConfig.from_mapping({"joint_ranges": [[-1, 1]] * 3})


def test_feedforward_inverts_the_model() -> None:
    """forward_dynamics(q, qd, tau_ff(q, qd, qdd)) == qdd (Eq 2.4-2.5)."""
    rng = np.random.default_rng(3)
    ff = FeedForward(default_params())
    out = np.zeros(3)
    for _ in range(50):
        q, qd, qdd = rng.uniform(-3, 3, 3), rng.uniform(-2, 2, 3), rng.uniform(-5, 5, 3)
        ff.compute(q, qd, qdd, out)
        np.testing.assert_allclose(forward_dynamics(q, qd, out), qdd, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(feedforward_torque(q, qd, qdd, default_params()), out)


def test_feedforward_alone_makes_the_plant_follow_the_reference() -> None:
    """Open loop, tau = tau_ff at the reference: the plant tracks a 2 s quintic closely."""
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, -0.5], "tilt": 0.3, "arrive": 2.0}, 0)
    plant = Plant(dt=cfg.dt)
    ff = FeedForward(default_params())
    q, qd, qdd, tau = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    worst = 0.0
    for k in range(2000):
        # The torque held over [k, k+1) is the one for the middle of the interval.
        s = p.state(k)
        s1 = p.state(k + 1)
        q[:] = [(a + b) / 2 for a, b in zip(s[0:3], s1[0:3], strict=True)]
        qd[:] = [(a + b) / 2 for a, b in zip(s[3:6], s1[3:6], strict=True)]
        qdd[:] = [(a + b) / 2 for a, b in zip(s[6:9], s1[6:9], strict=True)]
        ff.compute(q, qd, qdd, tau)
        plant.step(tau)
        worst = max(worst, float(np.max(np.abs(plant.q - np.array(s1[0:3])))))
    assert worst < 1e-3
