"""Joint friction of a plant file (Stribeck + viscous, sticking) against independent physics.

Expected values come from closed forms of a single joint's motion (Coulomb: constant
deceleration; Coulomb + viscous: J w' = -f w - c), with the joint's inertia read off the mass
matrix at the pose (with the other joints held, the reduced mass matrix is B_ii), and from the
model's own energy and gravity functions, which the friction code does not touch.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gimbal_rt.model import (
    Plant,
    default_params,
    gravity_torque,
    kinetic_energy,
    load_params,
    mass_matrix,
    potential_energy,
)
from gimbal_rt.model.dynamics import friction_torque
from gimbal_rt.model.integrator import rhs
from gimbal_rt.model.params import FrictionParams, GimbalParams, with_friction

DT = 1e-3
HELD = 100.0  # N m of breakaway: a joint that must not move in the experiment


def plant(viscous: tuple[float, float, float], coulomb: tuple[float, float, float],
          static: tuple[float, float, float] | None = None,
          vs: tuple[float, float, float] = (0.01, 0.01, 0.01)) -> GimbalParams:
    return with_friction(default_params(), FrictionParams(
        viscous, coulomb, static if static is not None else coulomb, vs))


def _run_until_stopped(p: Plant, axis: int, limit: int = 20_000) -> int:
    k = 0
    while p.qd[axis] != 0.0 and k < limit:
        p.step((0.0, 0.0, 0.0))
        k += 1
    return k


def test_friction_curve_is_the_stated_formula() -> None:
    p = plant((0.2, 0.3, 0.4), (0.1, 0.05, 0.0), (0.15, 0.05, 0.02), (0.01, 0.02, 0.03))
    for v in (-0.5, -0.01, 1e-4, 0.02, 3.0):
        got = friction_torque((v, v, v), p)
        for i, (f, c, s, w) in enumerate(((0.2, 0.1, 0.15, 0.01), (0.3, 0.05, 0.05, 0.02),
                                          (0.4, 0.0, 0.02, 0.03))):
            want = f * v + (c + (s - c) * math.exp(-((v / w) ** 2))) * math.copysign(1.0, v)
            assert got[i] == pytest.approx(want, rel=1e-14, abs=1e-15)
    assert friction_torque((0.0, 0.0, 0.0), p) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("axis", [0, 2])  # joints 1 and 3: gravity does not act on them
def test_coulomb_stop_time_and_distance(axis: int) -> None:
    """Released at qd0 with no torque and Coulomb friction c only: J qdd = -c, so it stops
    after t = J qd0 / c having turned J qd0^2 / (2 c)."""
    c, qd0 = 0.1, 2.0
    visc = [1.0, 1.0, 1.0]
    visc[axis] = 0.0
    coul = [0.0, 0.0, 0.0]
    coul[axis] = c
    stat = [HELD, HELD, HELD]
    stat[axis] = c
    par = plant((visc[0], visc[1], visc[2]), (coul[0], coul[1], coul[2]),
                (stat[0], stat[1], stat[2]))
    q0 = (0.2, 0.3, -0.4)
    v0 = [0.0, 0.0, 0.0]
    v0[axis] = qd0
    p = Plant(par, q0, v0, dt=DT)
    J = mass_matrix(q0)[axis, axis]  # the others held: the reduced mass matrix is B_ii
    t_stop = J * qd0 / c
    k = _run_until_stopped(p, axis)
    assert abs(k * DT - t_stop) <= DT + 0.01 * t_stop
    # the stop is located within the step: the distance is exact up to round-off (3e-15)
    assert p.q[axis] - q0[axis] == pytest.approx(J * qd0**2 / (2.0 * c), rel=1e-9)
    # the held joints never moved, to the bit
    others = [i for i in range(3) if i != axis]
    assert all(p.q[i] == q0[i] and p.qd[i] == 0.0 for i in others)


def test_coulomb_and_viscous_stop_time_closed_form() -> None:
    """J w' = -f w - c from w0: t = (J / f) ln(1 + f w0 / c)."""
    c, f, qd0 = 0.1, 0.05, 2.0
    par = plant((f, 1.0, 1.0), (c, 0.0, 0.0), (c, HELD, HELD))
    q0 = (0.0, -0.5, 0.7)
    p = Plant(par, q0, (qd0, 0.0, 0.0), dt=DT)
    J = mass_matrix(q0)[0, 0]
    t_stop = (J / f) * math.log(1.0 + f * qd0 / c)
    k = _run_until_stopped(p, 0)
    assert abs(k * DT - t_stop) <= DT + 0.01 * t_stop
    # distance: integral of w(t) = (w0 + c/f) (J/f) (1 - e^{-f t/J}) - (c/f) t
    dist = (qd0 + c / f) * (J / f) * (1.0 - math.exp(-f * t_stop / J)) - (c / f) * t_stop
    assert p.q[0] - q0[0] == pytest.approx(dist, rel=1e-9)  # measured 3e-15


def test_breakaway_accelerates_with_the_reduced_mass_matrix() -> None:
    """From rest with torque above breakaway, joint 1 (joints 2 and 3 held) moves with
    qdd = (tau - c) / B11 exactly (static = coulomb: no Stribeck term); below it, not at all."""
    c = 0.1
    par = plant((0.0, 1.0, 1.0), (c, 0.0, 0.0), (c, HELD, HELD))
    q0 = (0.0, 0.4, -0.3)
    B11 = mass_matrix(q0)[0, 0]
    p = Plant(par, q0, dt=DT)
    for _ in range(200):
        p.step((0.3, 0.0, 0.0))
    t = 200 * DT
    a = (0.3 - c) / B11
    assert p.qd[0] == pytest.approx(a * t, rel=1e-9)
    assert p.q[0] == pytest.approx(0.5 * a * t * t, rel=1e-9)
    still = Plant(par, q0, dt=DT)
    for _ in range(200):
        still.step((0.099, 0.0, 0.0))
    assert still.state == (0.0, 0.4, -0.3, 0.0, 0.0, 0.0)


def test_gravity_below_breakaway_holds_above_it_falls() -> None:
    """Link 2 at q2 = 0.6, where gravity pulls with |g2|: a breakaway 5 % above holds it to
    the bit, 5 % below lets it fall the way gravity pulls."""
    q0 = (0.0, 0.6, 0.0)
    g2 = float(gravity_torque(q0)[1])
    assert abs(g2) > 0.5  # a real load (the model's gravity torque, N m)
    for factor, moves in ((1.05, False), (0.95, True)):
        s = factor * abs(g2)
        par = plant((1.0, 1.0, 1.0), (0.0, 0.8 * s, 0.0), (0.0, s, 0.0))
        p = Plant(par, q0, dt=DT)
        for _ in range(300):
            p.step((0.0, 0.0, 0.0))
        if moves:
            assert (p.q[1] - q0[1]) * -g2 > 1e-3  # falls along -g2 (qdd = -B^-1 g at rest)
        else:
            assert p.state == (0.0, 0.6, 0.0, 0.0, 0.0, 0.0) and p.stuck[1]


def test_energy_never_increases_without_input() -> None:
    """Kinetic + potential energy (the model's functions) is non-increasing, step by step,
    with friction of every kind on every joint, through stops and breakaways. Allowed per
    step: 1e-12 J of round-off (the energy is ~1 J)."""
    rng = np.random.default_rng(5)
    for case in range(3):
        v, c, w = (rng.uniform(0.0, 0.2, 3), rng.uniform(0.02, 0.15, 3),
                   rng.uniform(0.005, 0.05, 3))
        par = plant((v[0], v[1], v[2]), (c[0], c[1], c[2]),
                    (1.4 * c[0], 1.4 * c[1], 1.4 * c[2]), (w[0], w[1], w[2]))
        q0 = tuple(rng.uniform(-1.0, 1.0, 3))
        p = Plant(par, q0, tuple(rng.uniform(-4.0, 4.0, 3)), dt=DT)
        e = kinetic_energy(p.q, p.qd, par) + potential_energy(p.q, par)
        worst = -math.inf
        for _ in range(3000):
            p.step((0.0, 0.0, 0.0))
            e2 = kinetic_energy(p.q, p.qd, par) + potential_energy(p.q, par)
            worst = max(worst, e2 - e)
            e = e2
        assert worst <= 1e-12, (case, worst)


def test_no_chattering_at_rest() -> None:
    """A joint that came to rest under a torque below breakaway stays at exactly 0.0 rad/s
    and the same angle for 1,000 steps (a smooth Coulomb law would chatter around zero)."""
    par = load_params(Path(__file__).parent / "data" / "plant-sticky.toml")
    fr = par.friction
    assert fr is not None
    p = Plant(par, (0.0, 0.0, 0.0), (1.0, 0.0, 2.0), dt=DT)
    tau = (0.5 * fr.static[0], 0.0, 0.5 * fr.static[2])
    for _ in range(3000):
        p.step(tau)
        if p.qd[0] == 0.0 and p.qd[2] == 0.0:
            break
    assert p.stuck[0] and p.stuck[2]
    q = p.q
    for _ in range(1000):
        p.step(tau)
        assert p.qd[0] == 0.0 and p.qd[2] == 0.0
    assert p.q[0] == q[0] and p.q[2] == q[2]


def test_slipping_motion_matches_a_tight_reference() -> None:
    """Away from zero velocity the friction is smooth: the event-based plant agrees with
    solve_ivp (DOP853, rtol 1e-12) on the slipping dynamics within 1e-6 rad after 0.3 s."""
    par = plant((0.1, 0.2, 0.05), (0.1, 0.1, 0.05), (0.15, 0.12, 0.06), (0.02, 0.02, 0.02))
    x0 = [0.1, 0.2, -0.3, 4.0, -5.0, 6.0]
    tau = np.array([0.2, -0.1, 0.3])
    p = Plant(par, x0[:3], x0[3:], dt=DT)
    for _ in range(300):
        p.step(tau)
    f = rhs(par)
    ref = solve_ivp(f, (0.0, 0.3), x0, args=(tau,), method="DOP853", rtol=1e-12, atol=1e-12)
    assert np.all(np.sign(ref.y[3:, :]) == np.sign(np.array(x0[3:]))[:, None])  # no stop
    assert np.abs(p.q - ref.y[:3, -1]).max() < 1e-6
    assert np.abs(p.qd - ref.y[3:, -1]).max() < 1e-5


def test_shipped_parameters_keep_the_smooth_path_to_the_bit(tmp_path: Path) -> None:
    """A file with Coulomb 0 (written out) is the thesis' model: the same hash and the same
    trajectory, bit for bit, as the shipped file."""
    from importlib import resources

    text = resources.files("gimbal_rt.data").joinpath("gimbal_params.toml").read_text()
    f = tmp_path / "p.toml"
    f.write_text(text.replace("viscous = 1.0", "viscous = [1.0, 1.0, 1.0]\ncoulomb = [0, 0, 0]"
                              "\nstatic = [0.0, 0.0, 0.0]\nstribeck_velocity = 0.02"))
    p = load_params(f)
    assert p.friction is None and p.hash == default_params().hash
    a, b = Plant(p, (0.1, 0.2, 0.3), (1.0, -1.0, 0.5)), Plant(None, (0.1, 0.2, 0.3),
                                                           (1.0, -1.0, 0.5))
    for k in range(500):
        tau = (math.sin(k * 0.01), 0.5, -0.2)
        a.step(tau)
        b.step(tau)
    assert a.state == b.state
