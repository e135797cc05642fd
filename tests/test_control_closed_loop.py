"""Closed-loop behaviour of the LPV I-PD against the full model (thesis 3.4, Figs 3.8 and 3.9),
through the shipped scenarios and the busless runner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.sim.runner import SimResult, SimRunner
from gimbal_rt.sim.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
DESIGN_SETTLING = (3.0, 2.0, 1.5)  # s, thesis Appendix B
# Torque of the 0.5 rad steps, about 2x the measured peaks (0.395, 2.100, 0.679 N m).
STEP_TORQUE = (0.8, 4.2, 1.4)


def _run(name: str, **changes: object) -> SimResult:
    sc = load_scenario(SCENARIOS / name)
    if changes:
        import dataclasses

        sc = dataclasses.replace(sc, **changes)  # type: ignore[arg-type]
    return SimRunner(sc).run()


@pytest.fixture(scope="module")
def steps() -> SimResult:
    return _run("fig-3-8-steps.toml")


def test_fig_3_8_steps_no_overshoot_and_settle_in_time(steps: SimResult) -> None:
    for ax, ts, tq in zip(steps.summary["axes"], DESIGN_SETTLING, STEP_TORQUE, strict=True):
        assert ax["step_rad"] == pytest.approx(0.5, abs=1e-4)
        # measured 0.0024 / 0.0008 / 0.0004 %: bound 2x the worst (the line was 1 %)
        assert ax["overshoot_pct"] <= 0.005
        assert ax["settling_time_s"] is not None
        # measured 3.294 / 1.955 / 1.701 s against the design's 3 / 2 / 1.5 s (<= 1.13 x)
        assert ax["settling_time_s"] <= 1.2 * ts
        assert ax["max_abs_torque_nm"] < tq


def test_fig_3_8_steps_zero_steady_state_error(steps: SimResult) -> None:
    rec = steps.record
    assert rec is not None
    last = rec.t >= rec.t[-1] - 0.5  # the last half second
    err = rec.q[last] - rec.q_ref[last]
    # Integral action: what is left is the absolute encoder's quantum (2 pi / 2^18 = 24 urad)
    # and its noise, not a bias.
    # Measured: mean 2.7e-6 rad (link 1), max 8.4e-6 rad; bounds at about 2x.
    assert np.max(np.abs(np.mean(err, axis=0))) < 6e-6
    assert np.max(np.abs(err)) < 1.7e-5


def test_fig_3_8_steps_with_ftc_in_the_loop_match() -> None:
    import dataclasses

    from gimbal_rt.control.controller import ControllerConfig

    sc = load_scenario(SCENARIOS / "fig-3-8-steps.toml")
    sc = dataclasses.replace(sc, mode="lpv-ftc",
                             controller=ControllerConfig(mode="lpv-ftc", ipd=sc.controller.ipd))
    res = SimRunner(sc).run()
    for ax, ts in zip(res.summary["axes"], DESIGN_SETTLING, strict=True):
        assert ax["overshoot_pct"] <= 0.006  # measured 0.0026 / 0.0004 / 0.0005 %
        assert ax["settling_time_s"] <= 1.2 * ts  # measured 3.284 / 1.965 / 1.699 s
    # No fault, no false alarm: the estimators never moved.
    for s in res.summary["ftc"]["sensors"]:
        assert s["gamma"] == 1.0 and s["offset"] == 0.0


def test_fig_3_9_link2_sinusoid_crosses_zero_without_losing_stability() -> None:
    res = _run("fig-3-9-sine-link2.toml")
    rec = res.record
    assert rec is not None
    q2, r2 = rec.q[:, 1], rec.q_ref[:, 1]
    crossings = np.nonzero(np.diff(np.signbit(q2)))[0]
    assert len(crossings) >= 8  # 40 s of a 10 s period: 8 sign changes (9 measured)
    err = q2 - r2
    # Bounded and periodic: the error of the last period repeats the one before (no growth).
    per = 10_000
    a, b = err[-2 * per:-per], err[-per:]
    assert np.max(np.abs(b - a)) < 6e-5  # measured 3.1e-5 rad
    # Worst tracking error within 0.3 s of a zero crossing of q2 (I-PD lag included).
    worst = max(float(np.max(np.abs(err[max(k - 300, 0):k + 300]))) for k in crossings[1:])
    assert worst < 0.3  # measured 0.261 rad
    assert res.summary["axes"][1]["max_abs_torque_nm"] < 3.0  # measured 1.77 N m


def test_fig_3_9_with_feedforward_the_crossings_are_clean() -> None:
    res = _run("fig-3-9-sine-link2-feedforward.toml")
    rec = res.record
    assert rec is not None
    q2, err = rec.q[:, 1], rec.q[:, 1] - rec.q_ref[:, 1]
    crossings = [k for k in np.nonzero(np.diff(np.signbit(q2)))[0] if k > 1000]
    assert len(crossings) >= 7
    worst = max(float(np.max(np.abs(err[k - 300:k + 300]))) for k in crossings)
    assert worst < 2.1e-4  # rad, the region change included; measured 1.05e-4 rad
