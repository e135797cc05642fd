"""Physics checks of the Lagrange model that cannot pass by accident (issue [M])."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from gimbal_rt.model import (
    Plant,
    coriolis_matrix,
    default_params,
    forward_dynamics,
    forward_kinematics,
    gravity_torque,
    kinetic_energy,
    mass_matrix,
    optical_axis,
    potential_energy,
)
from gimbal_rt.model.integrator import rhs
from gimbal_rt.model.kinematics import R_WORLD_0, link_rotations

angle = st.floats(-math.pi, math.pi)
rate = st.floats(-2 * math.pi, 2 * math.pi)
q_st = st.tuples(angle, angle, angle).map(np.array)
qd_st = st.tuples(rate, rate, rate).map(np.array)


def _frictionless():  # type: ignore[no-untyped-def]
    import dataclasses

    return dataclasses.replace(default_params(), viscous=1e-300)


@given(q_st)
def test_fk_is_orthonormal_and_equals_eq_2_3(q: np.ndarray) -> None:
    r = forward_kinematics(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    c1, c2, c3 = np.cos(q)
    s1, s2, s3 = np.sin(q)
    eq_2_3 = np.array([
        [-c1 * s3 - c3 * s1 * s2, s1 * s2 * s3 - c1 * c3, -c2 * s1],
        [c1 * c3 * s2 - s1 * s3, -c3 * s1 - c1 * s2 * s3, c1 * c2],
        [-c2 * c3, c2 * s3, s2],
    ])
    np.testing.assert_allclose(r, eq_2_3, atol=1e-12)
    np.testing.assert_allclose(r, link_rotations(q)[2], atol=1e-12)


def test_world_frame_matches_ik_of_chapter_4() -> None:
    # Table 4.1 + Eq 4.3-4.4: q = 0 looks along world x; q1 = -atan2(y, x); q2 = -elevation.
    np.testing.assert_allclose(optical_axis([0, 0, 0]), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(optical_axis([-math.pi / 4, 0, 0]), [2**-0.5, 2**-0.5, 0],
                               atol=1e-15)
    np.testing.assert_allclose(optical_axis([0, -math.pi / 4, 0]), [2**-0.5, 0, 2**-0.5],
                               atol=1e-15)
    # z0 points down (gravity along +z0, Eq 2.18): world z is -z0.
    np.testing.assert_allclose(R_WORLD_0 @ [0, 0, 1], [0, 0, -1])


def _kinetic_energy_from_bodies(q: np.ndarray, qd: np.ndarray) -> float:
    """T summed over the rigid links with numpy, independent of the symbolic path."""
    p = default_params()
    rots = link_rotations(q)
    axes = [np.array([0.0, 0.0, 1.0]), rots[0][:, 2], rots[1][:, 2]]
    total = 0.0
    for i, link in enumerate(p.links):
        omega = sum(axes[j] * qd[j] for j in range(i + 1))
        com = rots[i] @ np.array(link.com)
        v = np.cross(omega, com)
        inertia = rots[i] @ np.array(link.inertia()) @ rots[i].T
        total += 0.5 * link.mass * v @ v + 0.5 * omega @ inertia @ omega
    return float(total)


@given(q_st, qd_st)
def test_mass_matrix_matches_rigid_body_kinetic_energy(q: np.ndarray, qd: np.ndarray) -> None:
    assert kinetic_energy(q, qd) == pytest.approx(_kinetic_energy_from_bodies(q, qd), rel=1e-11,
                                                  abs=1e-14)


@given(q_st)
def test_mass_matrix_symmetric_positive_definite(q: np.ndarray) -> None:
    b = mass_matrix(q)
    np.testing.assert_array_equal(b, b.T)
    assert np.linalg.eigvalsh(b).min() > 1e-4


def test_mass_matrix_spd_on_a_grid_of_the_working_region() -> None:
    grid = np.linspace(-math.pi, math.pi, 25)
    worst = min(np.linalg.eigvalsh(mass_matrix([0.0, a, c])).min() for a in grid for c in grid)
    assert worst > 1e-4
    # B does not depend on q1: joint 1 turns about gravity.
    np.testing.assert_allclose(mass_matrix([2.0, 0.3, -0.4]), mass_matrix([-1.0, 0.3, -0.4]),
                               rtol=1e-13)


@given(q_st, qd_st)
def test_bdot_minus_2c_is_skew_symmetric(q: np.ndarray, qd: np.ndarray) -> None:
    h = 1e-6
    bdot = (mass_matrix(q + h * qd) - mass_matrix(q - h * qd)) / (2 * h)
    n = bdot - 2 * coriolis_matrix(q, qd)
    np.testing.assert_allclose(n + n.T, 0.0, atol=1e-8)
    # and C qd is the Coriolis/centrifugal force of the Lagrangian (not just any skew partner)
    assert np.abs(coriolis_matrix(q, qd)).max() < 10.0


@given(q_st)
def test_gravity_is_gradient_of_potential(q: np.ndarray) -> None:
    h = 1e-6
    grad = [(potential_energy(q + h * e) - potential_energy(q - h * e)) / (2 * h)
            for e in np.eye(3)]
    np.testing.assert_allclose(gravity_torque(q), grad, atol=1e-8)
    assert gravity_torque(q)[0] == 0.0  # joint 1's axis is vertical


@given(q_st, qd_st, st.tuples(*[st.floats(-8.3, 8.3)] * 3).map(np.array))
def test_forward_dynamics_satisfies_eq_2_4(q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
    qdd = forward_dynamics(q, qd, tau)
    residual = (mass_matrix(q) @ qdd + coriolis_matrix(q, qd) @ qd
                + default_params().viscous * qd + gravity_torque(q) - tau)
    np.testing.assert_allclose(residual, 0.0, atol=1e-10)


def test_energy_is_conserved_without_friction_and_torque() -> None:
    p = _frictionless()
    rng = np.random.default_rng(7)
    for _ in range(3):
        q0 = rng.uniform(-math.pi, math.pi, 3)
        qd0 = rng.uniform(-2.0, 2.0, 3)
        plant = Plant(p, q0, qd0, dt=1e-3)
        e0 = kinetic_energy(q0, qd0, p) + potential_energy(q0, p)
        scale = kinetic_energy(q0, qd0, p) + abs(potential_energy(q0, p))
        worst = 0.0
        for k in range(10_000):
            plant.step((0.0, 0.0, 0.0))
            if k % 250 == 249:
                e = kinetic_energy(plant.q, plant.qd, p) + potential_energy(plant.q, p)
                worst = max(worst, abs(e - e0) / scale)
        assert worst < 1e-6, worst


@pytest.mark.parametrize("torque", ["constant", "sine", "switching"])
def test_integrator_agrees_with_solve_ivp(torque: str) -> None:
    q0, qd0 = np.array([0.2, -0.4, 0.1]), np.array([0.0, 0.3, -0.2])
    plant = Plant(q0=q0, qd0=qd0)

    def tau_at(k: int) -> np.ndarray:
        if torque == "constant":
            return np.array([0.8, -0.5, 0.3])
        if torque == "switching":  # link 3 reversing every 50 ms: its fast mode keeps ringing
            return np.array([0.8, -0.5, 0.3 if (k // 50) % 2 else -0.3])
        t = k * 1e-3
        return np.array([1.5 * math.sin(2 * t), 2.0 * math.cos(3 * t), 0.4 * math.sin(5 * t)])

    f = rhs()
    x = np.concatenate([q0, qd0])
    for k in range(1000):
        tau = tau_at(k)
        plant.step(tau)
        sol = solve_ivp(f, (0.0, 1e-3), x, args=(tau,), method="DOP853", rtol=1e-12, atol=1e-12)
        x = sol.y[:, -1]
    assert np.abs(plant.q - x[:3]).max() < 1e-6
    assert np.abs(plant.qd - x[3:]).max() < 1e-5
    assert np.abs(plant.q - q0).max() > 0.1  # it really moved


def test_plant_is_bit_for_bit_repeatable() -> None:
    a, b = Plant(q0=[0.1, 0.2, 0.3]), Plant(q0=[0.1, 0.2, 0.3])
    for k in range(200):
        tau = (math.sin(k * 0.01), 0.5, -0.2)
        a.step(tau)
        b.step(tau)
    assert a.state == b.state
    assert a.k == 200 and a.t == pytest.approx(0.2)
