"""The LPV I-PD law (thesis Eq 3.13-3.14, 3.23-3.24) and what we add to it: torque limit,
anti-windup, bumpless region changes, bit-for-bit determinism, no allocation per step."""

from __future__ import annotations

import math
import random
import tracemalloc

import numpy as np
import pytest

from gimbal_rt.control.controller import ControllerConfig, GimbalController
from gimbal_rt.control.ipd import IpdConfig, LpvIpd
from gimbal_rt.model import default_params
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict
from gimbal_rt.synthesis.gains import Gains, default_gains


@pytest.fixture(scope="module")
def gains() -> Gains:
    return default_gains(default_params())


def test_law_is_k_times_augmented_state_with_reference_only_in_integral(gains: Gains) -> None:
    c = LpvIpd(gains.controller, IpdConfig(torque_limit=(1e3, 1e3, 1e3)))
    c.reset((0.0, 0.0, 0.0))
    k1, k3 = gains.controller.k1, gains.controller.k3
    q, v = (0.2, 0.3, -0.4), (0.1, -0.2, 0.05)
    tau_a = c.step(*q, *v, 0.0, 0.0, 0.0).copy()
    c.reset((0.0, 0.0, 0.0))
    tau_b = c.step(*q, *v, 5.0, -5.0, 5.0).copy()
    # The reference does not act on this cycle's torque (no proportional kick, Fig 3.7) ...
    assert np.array_equal(tau_a, tau_b)
    assert tau_a[0] == pytest.approx(k1[0] * q[0] + k1[1] * v[0])
    assert tau_a[2] == pytest.approx(k3[0] * q[2] + k3[1] * v[2])
    # ... only through xi_dot = q - r (Eq 3.13), K = [-kp, -kd, -ki] (Eq 3.14).
    assert c.xi1 == pytest.approx((q[0] - 5.0) * 1e-3)
    tau_c = c.step(*q, *v, 5.0, -5.0, 5.0)
    assert tau_c[0] == pytest.approx(k1[0] * q[0] + k1[1] * v[0] + k1[2] * c.xi1 -
                                     k1[2] * (q[0] - 5.0) * 1e-3)


def test_link2_schedule_is_appendix_b2(gains: Gains) -> None:
    c = LpvIpd(gains.controller)
    for q2 in np.linspace(-math.pi, math.pi, 401):
        region = -1 if q2 < 0.0 else 1
        ours = c.k2_gains(float(q2), region)
        ref = gains.controller.k2_floats(float(q2))
        assert ours == pytest.approx(ref, rel=1e-12, abs=1e-12)
    # Inside the hysteresis band the kept region gives its vertex gain at the clamp.
    assert c.k2_gains(0.0005, -1) == pytest.approx(gains.controller.k2_floats(-0.1))
    assert c.k2_gains(-0.0005, 1) == pytest.approx(gains.controller.k2_floats(0.1))


def _sweep_q2(gains: Gains, bumpless: bool) -> tuple[float, int]:
    """Drive q2 through 0 at 0.5 rad/s (open loop on the controller): the torque step in the
    cycle of the region change, beyond the step of the cycle before."""
    c = LpvIpd(gains.controller, IpdConfig(bumpless=bumpless, torque_limit=(1e3,) * 3))
    c.reset((0.0, -0.05, 0.0), u0=(0.0, 1.0, 0.0))
    us, switched_at = [], -1
    for k in range(200):
        q2 = -0.05 + 0.5 * k * 1e-3
        n = c.switches
        us.append(float(c.step(0.0, q2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0)[1]))
        if c.switches != n:
            switched_at = k
    j = switched_at
    return abs((us[j] - us[j - 1]) - (us[j - 1] - us[j - 2])), c.switches


def test_region_change_is_bumpless(gains: Gains) -> None:
    jump_on, n_on = _sweep_q2(gains, True)
    jump_off, n_off = _sweep_q2(gains, False)
    assert n_on == n_off == 1
    # Without the integrator re-set the torque jumps by (K_pos_min - K_neg_max) . x.
    assert jump_off > 0.02
    assert jump_on < 0.02 * jump_off


def test_hysteresis_stops_region_chatter(gains: Gains) -> None:
    rng = random.Random(1)
    for h, expect_few in ((1e-3, True), (0.0, False)):
        c = LpvIpd(gains.controller, IpdConfig(region_hysteresis=h))
        c.reset((0.0, 0.0, 0.0))
        for _ in range(2000):
            q2 = rng.gauss(0.0, 3e-5)  # noise of a sensor at rest at q2 = 0
            c.step(0.0, q2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert (c.switches <= 1) == expect_few


def _run(data: dict[str, object]) -> dict[str, object]:
    return SimRunner(scenario_from_dict(data)).run().summary


def test_anti_windup_when_a_goal_saturates_the_torque() -> None:
    # 2 rad steps on links 1 and 3 with 0.5 N m: the torque saturates for seconds.
    base = {"duration": 20.0, "seed": 1,
            "setpoint": [{"at": 0.0, "q": [2.0, 0.0, 2.0]}]}
    out = {}
    for aw in (True, False):
        s = _run({**base, "controller": {"mode": "lpv", "torque_limit": [0.5, 8.3, 0.5],
                                         "anti_windup": aw}})
        axes: list[dict[str, float]] = s["axes"]  # type: ignore[assignment]
        for i in (0, 2):
            assert axes[i]["max_abs_torque_nm"] <= 0.5 + 1e-12
        out[aw] = (axes[0]["overshoot_pct"], axes[2]["overshoot_pct"])
    # no wind-up: no overshoot (measured 0.00066 / 0.00011 %; bound 2x)
    assert max(out[True]) <= 0.0015
    # the thesis' law without it overshoots: measured 49.8 / 72.4 %, bound at half
    assert min(out[False]) > 25.0


def test_step_is_deterministic_to_the_bit(gains: Gains) -> None:
    rng = np.random.default_rng(3)
    seq = rng.normal(size=(3000, 9)) * 0.3
    outs = []
    for _ in range(2):
        c = GimbalController(gains, ControllerConfig(mode="lpv-ftc"), params=default_params())
        c.reset((0.0, 0.0, 0.0))
        outs.append(np.array([c.step(r[0:3], r[3:6], r[6:9]).copy() for r in seq]))
    assert np.array_equal(outs[0], outs[1])


def test_step_does_not_allocate(gains: Gains) -> None:
    c = GimbalController(gains, ControllerConfig(mode="lpv-ftc"), params=default_params())
    c.reset((0.1, 0.2, 0.3))
    q, v, r = [0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [0.5, -0.5, 0.5]
    for _ in range(2000):
        c.step(q, v, r)
    tracemalloc.start()
    try:
        for _ in range(200):
            c.step(q, v, r)
        base, _ = tracemalloc.get_traced_memory()
        for _ in range(20000):
            c.step(q, v, r)
        now, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert now - base < 2048  # bytes: nothing kept per step


def test_bad_config_is_refused(gains: Gains) -> None:
    with pytest.raises(ValueError, match="torque_limit"):
        IpdConfig(torque_limit=(8.3, -1.0, 8.3))
    with pytest.raises(ValueError, match="region_hysteresis"):
        IpdConfig(region_hysteresis=0.5)
    with pytest.raises(ValueError, match="controller.mode"):
        ControllerConfig(mode="pid")
    with pytest.raises(ValueError, match="open_loop"):
        ControllerConfig(mode="lpv", ftc_open_loop=True)
