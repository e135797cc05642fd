"""Observers of the FTC (thesis Eq 5.19, Section 5.3): exact discretisation and behaviour."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from gimbal_rt.ftc.observer import FullObserver, PositionObserver, discretize_observer
from gimbal_rt.model import control_model, default_params
from gimbal_rt.synthesis.gains import Gains, default_gains

DT = 1e-3


@pytest.fixture(scope="module")
def gains() -> Gains:
    return default_gains(default_params())


def test_discretisation_is_exact_for_held_torque_and_linear_inputs() -> None:
    # Link 3's model (fast mode -536 1/s, half a cycle) with an arbitrary observer gain.
    f = np.array([[-2.0, 1.0], [0.5, -536.25]])
    b = np.array([0.0, 536.25])
    g = np.array([[0.0, 1.9], [1.0, -0.8]])
    phi, gu, g0, g1 = discretize_observer(f, b, g, DT)
    x0, u, w0, w1 = np.array([0.3, -1.2]), 0.7, np.array([2.0, -0.5]), np.array([2.5, 0.25])

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        w = w0 + (w1 - w0) * t / DT
        return f @ x + b * u + g @ w

    ref = solve_ivp(rhs, (0.0, DT), x0, method="Radau", rtol=1e-12, atol=1e-14).y[:, -1]
    ours = phi @ x0 + gu * u + g0 @ w0 + g1 @ w1
    assert ours == pytest.approx(ref, rel=1e-9, abs=1e-12)
    # Forward Euler would put the fast mode at 1 - 0.536 instead of exp(-0.536).
    euler = np.eye(2) + DT * f
    lam_exact = np.sort(np.linalg.eigvals(scipy.linalg.expm(f * DT)).real)
    assert np.sort(np.linalg.eigvals(phi).real) == pytest.approx(lam_exact, rel=1e-12)
    assert abs(np.sort(np.linalg.eigvals(euler).real)[0] - lam_exact[0]) > 0.1


@pytest.mark.parametrize("link", [1, 2, 3])
def test_error_dynamics_are_the_designed_ones(gains: Gains, link: int) -> None:
    ol = gains.observer.link(link)
    for obs, position_only in ((FullObserver(ol), False), (PositionObserver(ol), True)):
        phi = obs.matrices[0]
        want = np.exp(np.linalg.eigvals(ol.error_matrix(position_only)) * DT)
        assert np.sort_complex(np.linalg.eigvals(phi)) == pytest.approx(np.sort_complex(want),
                                                                          rel=1e-9)
        assert max(abs(np.linalg.eigvals(phi))) < 1.0


def test_link2_observer_converges_and_tracks_with_gravity_as_known_input(gains: Gains) -> None:
    """Against link 2's own control model (gravity included): the estimation error of the
    C = I observer decays like its slowest designed pole and has no bias at rest."""
    cm = control_model()
    ol = gains.observer.link(2)
    obs = FullObserver(ol)
    a2 = cm.gravity_accel2
    q, v = 0.6, 0.0  # plant at rest, held by the gravity torque
    tau = -a2(q) / cm.b[1]
    obs.reset(q + 0.05, 0.0)  # 50 mrad initial error
    for _ in range(4000):  # 4 s; the model is at rest, so the inputs are constant
        obs.step(tau, a2(q), a2(q), q, q, v, v)
    slowest = min(abs(np.linalg.eigvals(ol.error_matrix(False)).real))
    assert abs(obs.q - q) < 0.05 * np.exp(-slowest * 4.0) * 1.5 + 1e-9
    for _ in range(20000):
        obs.step(tau, a2(q), a2(q), q, q, v, v)
    assert abs(obs.q - q) < 1e-9 and abs(obs.v) < 1e-9


def test_coasting_runs_the_model_without_sensor_correction(gains: Gains) -> None:
    ol = gains.observer.link(3)
    obs = FullObserver(ol)
    obs.reset(0.0, 0.0)
    b = control_model().b[2]
    for _ in range(100):
        obs.coast(0.01, 0.0, 0.0)  # 0.01 N m for 0.1 s on link 3: q = b tau / a (t - ...)
    # Link 3's model: qd -> b tau / 536.25 = tau, q ramps at ~0.01 rad/s.
    assert obs.v == pytest.approx(0.01 * b / -ol.a[1, 1], rel=1e-3)
    assert obs.q == pytest.approx(0.01 * (0.1 - 1.0 / 536.25), rel=2e-3)


def test_scheduled_input_gain_keeps_the_model_consistent(gains: Gains) -> None:
    """FtcAxis.step's known inputs: with the true input gain r b1 (here 1/B11 = 0.92 b1, as
    at q2 = 0) and the viscous damping through the same gain, the velocity path tracks a plant
    with that gain; told r = 1 (the constant mean of Eq 3.4) it is the model's prediction."""
    from gimbal_rt.ftc.pipeline import FtcAxis, FtcConfig

    ol = gains.observer.link(1)
    b, d, r = ol.b, -ol.a[1, 1] / ol.b, 0.92
    phi, gu, _, _ = discretize_observer(np.array([[0.0, 1.0], [0.0, -r * b * d]]),
                                        np.array([0.0, r * b]), np.zeros((2, 1)), DT)
    worst = {}
    for told in (r, 1.0):
        ax = FtcAxis(gains.observer, 1, FtcConfig(grace=10.0), lambda q: 0.0)
        x = np.zeros(2)
        err = 0.0
        for k in range(3000):
            u = 0.5 * np.sin(2.0 * np.pi * k * DT)  # torque over [k-1, k]
            if k:
                x = phi @ x + gu * u
            ax.step(float(x[0]), float(x[1]), float(u), told)
            err = max(err, abs(ax.qd_hat - x[1]))
        worst[told] = err
    assert worst[r] < 3e-4 and worst[1.0] > 30 * worst[r], worst  # ~1e-4 vs ~0.019
    # Steady state: b(q) (u - d v) has the model's steady velocity u / d whatever r is.
    ax = FtcAxis(gains.observer, 1, FtcConfig(grace=10.0), lambda q: 0.0)
    ax.step(0.0, 0.0, 0.0)
    for _ in range(5000):
        ax.step(ax.q_hat, ax.qd_hat, 0.2, 1.1)
    assert ax.qd_hat == pytest.approx(0.2 / d, rel=1e-6)


def test_disturbance_observer_learns_a_torque_the_model_lacks(gains: Gains) -> None:
    """ftc.observer = "disturbance": a plant that is the model plus a constant 0.2 N m (the
    kind of error a wrong gravity or friction makes at rest) is tracked, and the torque is
    learnt; while holding (a sensor suspect) the learnt torque stays frozen."""
    from gimbal_rt.ftc.observer import DisturbanceObserver

    link = gains.observer.link(1)
    lp = link.l_position
    obs = DisturbanceObserver(link, (15.0, 20.0, 25.0), (float(lp[0]), float(lp[1])), DT)
    assert np.sort(obs.track_poles.real) == pytest.approx([-25.0, -20.0, -15.0], rel=1e-6)
    a, b = np.asarray(link.a, dtype=float), float(link.b)
    tau_true = 0.2
    # The true plant over one cycle with the torque held (matrix exponential of [[A, B], 0]).
    big = np.zeros((3, 3))
    big[:2, :2] = a
    big[1, 2] = b
    e = scipy.linalg.expm(big * DT)
    x = np.array([0.1, 0.0])
    obs.reset(0.1, 0.0)
    y_prev = x[0]
    for k in range(2000):
        u = 0.05 * np.sin(2.0 * np.pi * k * DT)
        x = e[:2, :2] @ x + e[:2, 2] * (u + tau_true)
        obs.step(u, 0.0, 0.0, y_prev, float(x[0]))
        y_prev = float(x[0])
    assert obs.tau == pytest.approx(tau_true, abs=1e-4)
    assert abs(obs.q - x[0]) < 1e-6
    obs.tracking = False
    for _ in range(100):
        x = e[:2, :2] @ x + e[:2, 2] * (0.1 + tau_true)
        obs.step(0.1, 0.0, 0.0, y_prev, float(x[0]) + 0.3)  # the sensor jumped by 0.3 rad
        y_prev = float(x[0]) + 0.3
    assert obs.tau == pytest.approx(tau_true, abs=1e-4)
