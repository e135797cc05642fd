"""gimbal_rt.model.linalg against scipy (a library nobody here wrote): the matrix exponential,
observer pole placement and the bounded maximiser the service uses instead of scipy's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.signal

from gimbal_rt.model.linalg import expm, maximise_box, observer_gain


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("scale", [1e-3, 0.5, 3.0, 40.0])
def test_expm_matches_scipy(seed: int, scale: float) -> None:
    a = np.random.default_rng(seed).normal(size=(7, 7)) * scale
    ref = scipy.linalg.expm(a)
    assert np.allclose(expm(a), ref, rtol=1e-11, atol=1e-13 * np.abs(ref).max())


def test_expm_of_the_observers_block_matrix() -> None:
    # the shape discretize_observer builds: a stiff mode (-536 1/s, link 3) and nilpotent holds
    big = np.zeros((6, 6))
    big[:2, :2] = [[-1200.0, 1.0], [-2.4e5, -536.0]]
    big[:2, 2] = [0.0, 534.0]
    big[:2, 3:5] = [[0.0, 1200.0], [1.0, 2.4e5]]
    big[3:5, 5] = 1.0
    big *= 1e-3
    assert np.allclose(expm(big), scipy.linalg.expm(big), rtol=1e-11, atol=1e-12)
    assert np.array_equal(expm(np.zeros((3, 3))), np.eye(3))


@pytest.mark.parametrize("poles", [(-30.0, -60.0, -90.0), (-5.0, -5.0, -5.0),
                                   (-400.0, -800.0, -1200.0)])
def test_observer_gain_matches_place_poles(poles: tuple[float, float, float]) -> None:
    a = np.array([[0.0, 1.0, 0.0], [0.0, -0.55, 52.6], [0.0, 0.0, 0.0]])
    c = np.array([[1.0, 0.0, 0.0]])
    gain = observer_gain(a, c, poles)
    # the characteristic polynomial, not the eigenvalues: a triple pole's are ill-conditioned
    assert np.allclose(np.poly(a - gain.reshape(3, 1) @ c), np.poly(poles), rtol=1e-9)
    if len(set(poles)) == len(poles):  # place_poles refuses repeated poles for one output
        ref = scipy.signal.place_poles(a.T, c.T, list(poles)).gain_matrix.reshape(3)
        assert np.allclose(gain, ref, rtol=1e-9)


def test_observer_gain_refuses_what_it_cannot_place() -> None:
    with pytest.raises(ValueError, match="not observable"):
        observer_gain(np.diag([1.0, 2.0]), np.array([[1.0, 0.0]]), (-1.0, -2.0))
    with pytest.raises(ValueError, match="3 poles for a state of 2"):
        observer_gain(np.eye(2), np.array([[1.0, 0.0]]), (-1.0, -2.0, -3.0))


def test_maximise_box_finds_what_scipy_finds() -> None:
    def f(x: np.ndarray) -> float:  # a kink (abs) and a smooth bump, the maximum inside
        return float(abs(math.sin(x[0]) * math.cos(x[1])) + 0.3 * math.cos(x[0] - 0.4 * x[1]))

    lo, hi = [-1.0, -2.0], [2.0, 1.0]
    x, val = maximise_box(f, np.array([1.2, -0.3]), lo, hi, 0.1)
    ref = scipy.optimize.minimize(lambda z: -f(z), [1.2, -0.3], method="Nelder-Mead",
                                  options={"xatol": 1e-12, "fatol": 1e-14})
    assert val == pytest.approx(-ref.fun, rel=1e-9)
    assert all(a <= xi <= b for a, xi, b in zip(lo, x, hi, strict=True))
    # a maximum on the box's edge: held there, not stepped past it
    x1, v1 = maximise_box(lambda z: float(z[0]), np.array([0.0]), [-1.0], [0.7], 0.05)
    assert x1[0] == 0.7 and v1 == 0.7


def test_theta2_bounds_match_a_scipy_search() -> None:
    # Eq 3.10's theta_2 bounds (model.control polishes its grid with maximise_box), found again
    # here with scipy's bounded scalar search from the same model's b2 and gravity coefficients
    from gimbal_rt.model.control import Q2_CLAMP, WORK_Q, control_model

    cm = control_model()

    def th2(q2: float) -> float:
        return -cm.b[1] * (cm.gravity_cos * math.cos(q2) + cm.gravity_sin * math.sin(q2)) / q2

    def extreme(lo: float, hi: float, sign: float) -> float:
        grid = np.linspace(lo, hi, 4001)
        i = int(np.argmax([sign * th2(q) for q in grid]))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        r = scipy.optimize.minimize_scalar(lambda q: -sign * th2(q), bounds=(a, b),
                                           method="bounded", options={"xatol": 1e-12})
        return sign * max(-float(r.fun), sign * th2(lo), sign * th2(hi))

    want = [extreme(-WORK_Q, -Q2_CLAMP, -1.0), extreme(-WORK_Q, -Q2_CLAMP, 1.0),
            extreme(Q2_CLAMP, WORK_Q, -1.0), extreme(Q2_CLAMP, WORK_Q, 1.0)]
    assert [*cm.theta2_neg, *cm.theta2_pos] == pytest.approx(want, rel=1e-8)
