"""Model speed (issue [M]): qdd = f(q, qd, tau) median <= 10 us; one 1 ms plant step <= 40 us."""

from __future__ import annotations

import numpy as np

from gimbal_rt.model import Plant, forward_dynamics
from gimbal_rt.model.dynamics import forward_dynamics_scalar


def test_bench_forward_dynamics_scalar(benchmark) -> None:  # type: ignore[no-untyped-def]
    benchmark(forward_dynamics_scalar(), 0.1, -0.4, 0.7, 0.3, -0.2, 0.5, 0.5, 1.0, -0.2)


def test_bench_forward_dynamics_numpy_api(benchmark) -> None:  # type: ignore[no-untyped-def]
    q, qd, tau = np.array([0.1, -0.4, 0.7]), np.array([0.3, -0.2, 0.5]), np.array([0.5, 1, -0.2])
    benchmark(forward_dynamics, q, qd, tau)


def test_bench_plant_step_1ms(benchmark) -> None:  # type: ignore[no-untyped-def]
    plant = Plant(q0=[0.1, -0.4, 0.7])
    tau = (0.5, 1.0, -0.2)
    benchmark(plant.step, tau)
