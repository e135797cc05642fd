"""Fault estimators (thesis Eq 5.3-5.5, 5.9): RLS with forgetting, floor and residual gate,
against the Eq 5.5 pseudo-inverse it replaced."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from gimbal_rt.ftc.estimators import FaultPinv, FaultRls, KinematicFault

LAM = 0.9  # thesis: lambda = 0.9 at 100 Hz
T0 = 1.0 / (1.0 - LAM)


def _rls(threshold: float = 5e-3, hold: int = 100) -> FaultRls:
    return FaultRls(LAM, T0 * 1e-3**2, 1e-9, (0.1, 10.0), threshold, hold, 10.0)


def _moving(n: int, rng: np.random.Generator, noise: float = 5e-6) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    t = np.arange(n) * 0.01
    x = 0.5 * np.sin(2.0 * np.pi * t / 5.0)  # a sinusoid sampled at 100 Hz
    return x, rng.normal(0.0, noise, n)


@pytest.mark.parametrize("gamma, f", [(0.6, 0.0), (1.0, 0.3), (0.8, 0.2), (1.3, -0.1)])
def test_rls_identifies_a_fault_within_half_a_second_while_moving(gamma: float, f: float) -> None:
    rng = np.random.default_rng(1)
    x, n = _moving(400, rng)
    est = _rls()
    for k in range(100):  # 1 s healthy
        est.update(x[k], x[k] + n[k])
    assert (est.gamma, est.offset) == (1.0, 0.0)  # no evidence, nothing moved
    for k in range(100, 400):
        est.update(x[k], gamma * x[k] + f + n[k])
        if k == 150:  # 0.5 s after the change
            assert est.gamma == pytest.approx(gamma, abs=0.02)
            assert est.offset == pytest.approx(f, abs=0.02)
    assert est.gamma == pytest.approx(gamma, abs=2e-3)
    assert est.offset == pytest.approx(f, abs=2e-3)


def test_without_excitation_the_estimate_holds_and_invents_nothing() -> None:
    # With the gate (default): exactly nominal after 30 s at rest. With the floor alone, the
    # noise on the regressor only biases gamma slightly; compare the plain RLS below.
    for threshold, tol in ((5e-3, 1e-12), (0.0, 0.05)):
        rng = np.random.default_rng(2)
        est = _rls(threshold)
        for _ in range(3000):  # 30 s at rest at x = 0.4, noise on the estimate and sensor
            est.update(0.4 + rng.normal(0.0, 1e-5), 0.4 + rng.normal(0.0, 2e-5))
        assert est.gamma == pytest.approx(1.0, abs=tol)
        assert est.gamma * 0.4 + est.offset == pytest.approx(0.4, abs=1e-4)


def test_plain_rls_winds_up_without_excitation() -> None:
    """What the floor prevents: the same RLS with a vanishing floor wanders along
    gamma x0 + f = y0 (thesis Fig 5.20)."""
    rng = np.random.default_rng(2)
    est = FaultRls(LAM, 1e-12, 1e-12, (0.1, 10.0), 0.0, 10**9, 1.0)
    for _ in range(3000):
        est.update(0.4 + rng.normal(0.0, 1e-5), 0.4 + rng.normal(0.0, 2e-5))
    assert abs(est.gamma - 1.0) > 0.3


def test_a_jump_at_rest_is_taken_as_an_offset_and_gamma_holds() -> None:
    est = _rls()
    for _ in range(100):
        est.update(0.4, 0.4)
    for _ in range(50):
        est.update(0.4, 0.4 + 0.3)  # offset fault while the axis does not move
    # At rest gamma cannot be told from f; the reading is explained where it is (exact for
    # the virtual sensor at this position) and gamma is not invented.
    assert est.gamma == pytest.approx(1.0, abs=0.01)
    assert est.gamma * 0.4 + est.offset == pytest.approx(0.7, abs=1e-4)


def test_gate_holds_below_threshold_and_stops_after_hold() -> None:
    est = _rls(threshold=5e-3, hold=20)
    rng = np.random.default_rng(3)
    x, n = _moving(600, rng)
    for k in range(600):
        y = x[k] + 2e-3 + n[k]  # a 2 mrad bias: below the threshold, never acted on
        est.update(x[k], y)
    assert (est.gamma, est.offset, est.updates) == (1.0, 0.0, 0)
    est.update(x[0], x[0] + 0.1)  # evidence: starts an episode (this sample is left out)
    assert est.active and est.updates == 0
    for k in range(1, 200):
        est.update(x[k], x[k] + 0.1)
    assert not est.active  # 20 samples after the last large residual
    assert est.updates <= 40


def test_pinv_wanders_without_excitation_where_rls_holds() -> None:
    """The thesis' first estimator (Eq 5.5, n = 10): exact while moving, but at rest its
    minimum-norm solution gives gamma = x0 y0 / (x0^2 + 1), a false alarm."""
    rng = np.random.default_rng(4)
    x, n = _moving(300, rng)
    p = FaultPinv(10)
    for k in range(300):
        p.update(x[k], 0.7 * x[k] + n[k])
    assert p.gamma == pytest.approx(0.7, abs=0.01)
    p = FaultPinv(10)
    for _ in range(300):
        p.update(0.4, 0.4)
    assert p.gamma == pytest.approx(0.4 * 0.4 / (0.4**2 + 1.0), abs=1e-9)
    assert abs(p.gamma - 1.0) > 0.5


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="forgetting"):
        FaultRls(1.0, 1e-5)
    with pytest.raises(ValueError, match="floor"):
        FaultRls(0.9, 0.0)
    with pytest.raises(ValueError, match="gamma bounds"):
        FaultRls(0.9, 1e-5, gamma_bounds=(1.5, 2.0))
    with pytest.raises(ValueError, match="window"):
        FaultPinv(0)
    assert math.isfinite(FaultRls(0.9, 1e-5).gamma)


def test_excitation_aware_hold_waits_for_motion_to_identify_the_gain() -> None:
    """span > 0: an episode opened at rest stays open (offset explains the jump, gamma holds)
    until the regressor has spanned ``span``, so the gain is identified once the axis moves;
    a residual back above the gate after a quiet memory starts a fresh episode."""
    est = FaultRls(LAM, T0 * 1e-3**2, 1e-9, (0.1, 10.0), 5e-3, 20, 10.0, span=0.05,
                   max_hold=1000)
    for _ in range(100):
        est.update(0.4, 0.4)
    for _ in range(200):  # 2 s at rest with a 0.7 gain fault: ten times the hold
        est.update(0.4, 0.7 * 0.4)
    assert est.active
    assert est.gamma == pytest.approx(1.0, abs=0.01)
    assert est.gamma * 0.4 + est.offset == pytest.approx(0.28, abs=1e-4)
    for k in range(100):  # the axis moves: 0.4 -> 0.6
        x = 0.4 + 0.002 * k
        est.update(x, 0.7 * x)
    assert est.gamma == pytest.approx(0.7, abs=0.01)
    for _ in range(30):  # at rest again, the episode closes after the hold
        est.update(0.6, 0.42)
    assert not est.active
    capped = FaultRls(LAM, T0 * 1e-3**2, 1e-9, (0.1, 10.0), 5e-3, 20, 10.0, span=0.05,
                      max_hold=50)
    for _ in range(10):
        capped.update(0.4, 0.4)
    for _ in range(100):  # never moves: max_hold + hold samples later the episode is over
        capped.update(0.4, 0.28)
    assert not capped.active
    with pytest.raises(ValueError, match="threshold and hold"):
        FaultRls(0.9, 1e-5, span=-1.0)


def test_healthy_hypothesis_ends_an_episode_when_the_sensor_heals_at_rest() -> None:
    """healthy > 0: a gain identified while moving (0.8), the sensor healing while the axis
    rests. Without the test the episode ends at (0.8, 0.12), which explains the reading at
    that one point only; with it (1, 0) is declared after ``healthy_min`` samples. A real fault
    at rest is not taken for healthy: y - x is the fault itself."""
    rng = np.random.default_rng(3)
    x, n = _moving(300, rng)
    out = []
    for healthy in (0.0, 2e-3):
        est = FaultRls(LAM, T0 * 1e-3**2, 1e-9, (0.1, 10.0), 5e-3, 20, 10.0, 0.03, 0.012,
                       healthy=healthy, healthy_min=5)
        for k in range(300):
            est.update(x[k], 0.8 * x[k] + n[k])
        assert est.gamma == pytest.approx(0.8, abs=0.01)
        for _ in range(50):  # at rest at 0.6, still faulty
            est.update(0.6, 0.48)
        for k in range(50):  # healed at rest
            est.update(0.6, 0.6 + n[k])
            if k == 6:
                assert est.active == (healthy == 0.0)
        out.append((est.gamma, est.offset, est.healthy_snaps))
        if healthy:
            for _ in range(50):  # a new fault at rest: an offset, never "healthy"
                est.update(0.6, 0.42)
            assert est.healthy_snaps == 1
            assert est.gamma * 0.6 + est.offset == pytest.approx(0.42, abs=1e-4)
    assert out[0][0] == pytest.approx(0.8, abs=0.02) and out[0][2] == 0
    assert out[1] == (1.0, 0.0, 1)
    with pytest.raises(ValueError, match="threshold and hold"):
        FaultRls(0.9, 1e-5, healthy=-1.0)


def test_ftc_config_refuses_bad_coast_and_healthy_settings() -> None:
    from gimbal_rt.ftc.pipeline import FtcConfig

    with pytest.raises(ValueError, match="healthy_samples"):
        FtcConfig(healthy_samples=0)
    with pytest.raises(ValueError, match="coast_bias"):
        FtcConfig(coast_bias=-0.1)
    with pytest.raises(ValueError, match="healthy_position"):
        FtcConfig(healthy_position=-1e-3)
    with pytest.raises(ValueError, match="coast_gravity"):
        FtcConfig(coast_gravity=1)  # type: ignore[arg-type]


def _axis(est: KinematicFault, q_of_t: Callable[[float], float], fault: Callable[
        [float, float, float], tuple[float, float]], n: int, dt: float = 1e-3) -> float:
    """Drive ``est`` with a synthetic axis: true q(t), readings ``fault(t, q, qd)`` (the
    velocity a count difference over the cycle, as the drives measure), an onset flagged by
    the caller when the readings change. Returns the largest |virtual - true| position."""
    q_prev = q_of_t(0.0)
    prev: tuple[float, float] | None = None
    worst = 0.0
    for k in range(1, n + 1):
        t = k * dt
        q = q_of_t(t)
        qd = (q - q_prev) / dt
        q_prev = q
        yq, yv = fault(t, q, qd)
        # the pipeline's kinematic residual would flag this cycle: the readings' law changed
        law = fault(t, 1.0, 1.0), fault(t, 0.0, 0.0)
        onset = prev is not None and law != prev
        prev = law
        vq = (yq - est.fq) / est.gq
        est.step(yq, yv, vq, 1.0 if onset else 0.0, onset)
        if k > 1:
            worst = max(worst, abs((yq - est.fq) / est.gq - q))
    return worst


def test_kinematic_estimator_finds_gain_ratio_and_velocity_offset() -> None:
    """KinematicFault on a synthetic axis: q = 0.3 + 0.2 sin(2 t), sensors y_q = 0.7 q (a gain
    fault) and y_qd = qd + 0.2 (an offset) from 1 s on, while the axis moves. Kinematics
    determines rho = gamma_q / gamma_qd = 0.7 and f_qd = 0.2; the position continuity over the
    first 50 ms gives gamma_q, close to rho: hypothesis "velocity gain 1" (one fewer change),
    so the injected fault exactly."""
    est = KinematicFault(1e-3)
    worst = _axis(est, lambda t: 0.3 + 0.2 * math.sin(2.0 * t),
                  lambda t, q, qd: (0.7 * q, qd + 0.2) if t >= 1.0 else (q, qd), 3000)
    assert est.episodes == 1 and est.fallbacks == 0
    assert est.identified and est.choice == 1
    assert est.rho == pytest.approx(0.7, abs=2e-3)
    assert est.fv == pytest.approx(0.2, abs=2e-3)
    assert (est.gq, est.gv) == (pytest.approx(0.7, abs=2e-3), 1.0)
    assert est.fq == pytest.approx(0.0, abs=1e-3)
    # never a jump: the 0.09 rad the reading jumped by at the onset never reached the output
    assert worst < 2e-3


def _rest_then_move(t: float) -> float:
    """At rest at 0.5 rad until 1.5 s, then 0.2 rad over 2 s (smooth cosine)."""
    if t < 1.5:
        return 0.5
    s = min((t - 1.5) / 2.0, 1.0)
    return 0.5 + 0.1 * (1.0 - math.cos(math.pi * s))


@pytest.mark.parametrize("fault, expected, choice", [
    # q gain + qd offset: "velocity gain 1" has 2 changes, "position gain 1" 3
    ((0.7, 0.0, 1.0, 0.2), (0.7, 0.0, 1.0, 0.2), 1),
    # q offset + qd gain: 2 changes each way (a tie): the last-known position gain (1) stays
    ((1.0, 0.2, 0.7, 0.0), (1.0, 0.2, 0.7, 0.0), 5),
])
def test_kinematic_estimator_onset_at_rest_minimum_cardinality(
        fault: tuple[float, float, float, float], expected: tuple[float, float, float, float],
        choice: int) -> None:
    """An onset at rest (1 s), motion from 1.5 s: until then the virtual position holds the
    anchor (at rest any (gamma, f) that reads q0 is exact), then rho and f_qd from kinematics
    and the scale by the fewest changed parameters."""
    gq, fq, gv, fv = fault
    est = KinematicFault(1e-3)
    worst = _axis(est, _rest_then_move,
                  lambda t, q, qd: (gq * q + fq, gv * qd + fv) if t >= 1.0 else (q, qd), 4000)
    assert est.episodes == 1 and est.fallbacks == 0 and est.choice == choice
    for got, want in zip((est.gq, est.fq, est.gv, est.fv), expected, strict=True):
        assert got == pytest.approx(want, abs=3e-3)
    # the scale was wrong only while rho was not yet identified, over the first mrad of motion
    assert worst < 2e-3


def test_kinematic_estimator_fault_end_is_a_new_onset_and_healthy() -> None:
    """A fault (gain on both sensors' ratio, offset on the velocity) that ends while moving: the
    end is a new onset with its own anchor, and the healthy hypothesis is taken first."""
    est = KinematicFault(1e-3)

    def fault(t: float, q: float, qd: float) -> tuple[float, float]:
        return (0.7 * q, qd + 0.2) if 1.0 <= t < 2.5 else (q, qd)

    worst = _axis(est, lambda t: 0.3 + 0.2 * math.sin(2.0 * t), fault, 4000)
    assert est.episodes == 2 and est.fallbacks == 0 and est.choice == 4
    assert (est.gq, est.fq, est.gv, est.fv) == (1.0, 0.0, 1.0, 0.0)
    assert worst < 2e-3
