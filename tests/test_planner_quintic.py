"""Quintic segments (thesis Eq 4.6-4.19): boundary conditions and exact peaks."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from gimbal_rt.planner.quintic import (
    REST_PEAK_ACC,
    REST_PEAK_VEL,
    hull_bounds,
    peaks,
    quintic_coefficients,
    rest_to_rest_coefficients,
    speed_peaks,
)

val = st.floats(-10.0, 10.0, allow_nan=False)


def test_eq_4_19_is_eq_4_18_at_rest() -> None:
    c = quintic_coefficients(0.3, 0.0, 0.0, 1.7, 0.0, 0.0, 4.0)
    h = 1.4
    np.testing.assert_allclose(c, (6 * h, -15 * h, 10 * h, 0, 0, 0.3), atol=1e-15)
    np.testing.assert_allclose(rest_to_rest_coefficients(0.3, 1.7), c, atol=1e-15)


def test_fig_4_4_half_turn_in_5_s() -> None:
    """Fig 4.4: q0 = 0 to qf = pi in 5 s; peak speed 1.875 pi / 5, peak acc 10/sqrt3 pi / 25."""
    c = rest_to_rest_coefficients(0.0, math.pi)
    pmin, pmax, v, a = peaks(c)
    assert pmin == 0.0 and abs(pmax - math.pi) < 1e-14
    assert abs(v / 5.0 - REST_PEAK_VEL * math.pi / 5.0) < 1e-12
    assert abs(a / 25.0 - REST_PEAK_ACC * math.pi / 25.0) < 1e-12


@given(q0=val, v0=val, a0=val, qf=val, vf=val, af=val, t=st.floats(0.01, 50.0))
def test_boundary_conditions_hold(q0: float, v0: float, a0: float, qf: float, vf: float,
                                  af: float, t: float) -> None:
    c = np.array(quintic_coefficients(q0, v0, a0, qf, vf, af, t))
    d1, d2 = np.polyder(c), np.polyder(c, 2)
    scale = 1.0 + abs(q0) + abs(qf) + (abs(v0) + abs(vf)) * t + (abs(a0) + abs(af)) * t * t
    tol = 1e-12 * scale
    assert abs(np.polyval(c, 0.0) - q0) <= tol and abs(np.polyval(c, 1.0) - qf) <= tol
    assert abs(np.polyval(d1, 0.0) / t - v0) * t <= tol
    assert abs(np.polyval(d1, 1.0) / t - vf) * t <= tol
    assert abs(np.polyval(d2, 0.0) / t**2 - a0) * t * t <= tol
    assert abs(np.polyval(d2, 1.0) / t**2 - af) * t * t <= tol


@given(q0=val, v0=val, a0=val, qf=val, vf=val, af=val, t=st.floats(0.05, 20.0))
def test_peaks_bound_a_dense_sampling_and_are_attained(q0: float, v0: float, a0: float,
                                                       qf: float, vf: float, af: float,
                                                       t: float) -> None:
    c = quintic_coefficients(q0, v0, a0, qf, vf, af, t)
    pmin, pmax, v, a = peaks(c)
    x = np.linspace(0.0, 1.0, 20001)
    p = np.polyval(c, x)
    vs = np.abs(np.polyval(np.polyder(c), x))
    acc = np.abs(np.polyval(np.polyder(c, 2), x))
    eps = 1e-10
    # Never below what any sample shows (an accepted goal cannot exceed its limits) ...
    assert pmin <= p.min() + eps * (1 + abs(p.min())) and pmax >= p.max() - eps * (1 + abs(pmax))
    assert v >= vs.max() * (1 - eps) - eps and a >= acc.max() * (1 - eps) - eps
    # ... and not pessimistic: the dense grid comes within its own resolution of the peak.
    jerk_scale = float(np.abs(np.polyval(np.polyder(c, 3), x)).max()) + 1.0
    assert v - vs.max() <= jerk_scale * 1e-4 and a - acc.max() <= jerk_scale * 1e-3
    assert p.min() - pmin <= (v + 1) * 1e-4 and pmax - p.max() <= (v + 1) * 1e-4


@given(q0=val, v0=val, a0=val, qf=val, vf=val, af=val, t=st.floats(0.05, 20.0))
def test_hull_bounds_enclose_the_exact_peaks(q0: float, v0: float, a0: float, qf: float,
                                             vf: float, af: float, t: float) -> None:
    c = quintic_coefficients(q0, v0, a0, qf, vf, af, t)
    pmin, pmax, v, a = peaks(c)
    hmin, hmax, hv, ha = hull_bounds(c)
    slack = 1e-12 * (1.0 + sum(abs(x) for x in c))
    assert hmin <= pmin + slack and hmax >= pmax - slack
    assert hv >= v - slack and ha >= a - slack


@given(q0=val, v0=val, a0=val, qf=val, vf=val, af=val, t=st.floats(0.05, 20.0))
def test_speed_peaks_are_the_speed_part_of_peaks(q0: float, v0: float, a0: float, qf: float,
                                                 vf: float, af: float, t: float) -> None:
    c = quintic_coefficients(q0, v0, a0, qf, vf, af, t)
    assert speed_peaks(c) == peaks(c)[2:]
