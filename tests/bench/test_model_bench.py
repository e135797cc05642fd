"""Model speed (issue [M]): an evaluation of qdd = f(q, qd, tau) median <= 10 us (the scalar
fast path and the numpy API); one 1 ms plant step median <= 40 us. Timed as
tests/bench/budget.py says (per call, inputs pre-built, median, load-scaled)."""

from __future__ import annotations

import numpy as np
from budget import Load, check, median, time_calls

from gimbal_rt.model import Plant, forward_dynamics
from gimbal_rt.model.dynamics import forward_dynamics_scalar


def _states(n: int) -> list[tuple[float, ...]]:
    rng = np.random.default_rng(7)
    x = rng.uniform(-1.0, 1.0, size=(n, 9))
    return [tuple(r) for r in x.tolist()]


def test_bench_forward_dynamics_scalar() -> None:
    f = forward_dynamics_scalar()
    load = Load()
    us = time_calls(f, _states(2000) * 10, load)
    check("forward_dynamics_scalar", "median", median(us), 10.0, load)


def test_bench_forward_dynamics_numpy_api() -> None:
    args = [(np.array(s[0:3]), np.array(s[3:6]), np.array(s[6:9])) for s in _states(1000)]
    load = Load()
    us = time_calls(forward_dynamics, args * 10, load)
    check("forward_dynamics_numpy_api", "median", median(us), 10.0, load)


def test_bench_plant_step_1ms() -> None:
    plant = Plant(q0=[0.1, -0.4, 0.7])
    taus = [((0.5, 1.0, -0.2),)] * 20000  # a constant torque: the plant moves on every step
    load = Load()
    us = time_calls(plant.step, taus, load)
    check("plant_step_1ms", "median", median(us), 40.0, load)
