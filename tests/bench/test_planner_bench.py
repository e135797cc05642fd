"""Planner timing (run by `make bench` only): sampling per cycle, validating + planning a goal.

Budgets (issue [P]): sample <= 5 us per cycle; validate + plan one goal <= 200 us.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pytest_benchmark.fixture import BenchmarkFixture

from gimbal_rt.planner import FeedForward, GoalError, Planner, PlannerConfig, validate_goal


def _moving(cfg: PlannerConfig) -> Planner:
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, 0.5], "tilt": 0.2, "arrive": 1000.0}, 0)
    return p


def test_sample_continuous_1khz(benchmark: BenchmarkFixture) -> None:
    """Worst case: every cycle evaluates the quintics (no hold)."""
    p = _moving(PlannerConfig(sample_rate_hz=1000.0))
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    k = [1]

    def step() -> None:
        p.sample(k[0], q, qd, qdd)
        k[0] += 1

    benchmark(step)


def test_sample_held_5hz(benchmark: BenchmarkFixture) -> None:
    p = _moving(PlannerConfig(sample_rate_hz=5.0))
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    k = [1]

    def step() -> None:
        p.sample(k[0], q, qd, qdd)
        k[0] += 1

    benchmark(step)


def _submit_bench(benchmark: BenchmarkFixture, raw: dict[str, Any]) -> None:
    cfg = PlannerConfig()
    p = _moving(cfg)
    k = [1000]

    def plan() -> None:
        p.submit(validate_goal(raw, cfg), k[0])
        k[0] += 1

    benchmark(plan)


def test_validate_and_plan_mid_motion(benchmark: BenchmarkFixture) -> None:
    """The expensive path: the reference moves, so two blended quintics with exact peaks."""
    _submit_bench(benchmark, {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 10.0})


def test_validate_and_plan_at_rest(benchmark: BenchmarkFixture) -> None:
    """From rest (closed-form limits): a fresh planner per round."""
    cfg = PlannerConfig()
    raw = {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 10.0}

    def setup() -> tuple[tuple[Planner], dict[str, Any]]:
        return (Planner(cfg, [0.0, 0.0, 0.0]),), {}

    def plan(p: Planner) -> None:
        p.submit(validate_goal(raw, cfg), 0)

    benchmark.pedantic(plan, setup=setup, rounds=2000)


def test_feedforward(benchmark: BenchmarkFixture) -> None:
    ff = FeedForward()
    q, qd, qdd, out = np.array([0.3, -0.4, 0.1]), np.full(3, 0.2), np.full(3, 0.5), np.zeros(3)
    benchmark(ff.compute, q, qd, qdd, out)


_TOO_SOON = {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 0.05}


def test_validate_and_refuse_mid_motion(benchmark: BenchmarkFixture) -> None:
    """A goal too soon for the limits while moving: refused with the earliest feasible arrive
    time, which needs the search over durations (nothing changes, so one planner serves)."""
    cfg = PlannerConfig()
    p = _moving(cfg)
    k = [1000]

    def plan() -> None:
        try:
            p.submit(validate_goal(_TOO_SOON, cfg), k[0])
        except GoalError:
            pass
        else:  # pragma: no cover - the benchmark would measure the wrong path
            raise AssertionError("expected a refusal")
        k[0] += 1

    benchmark(plan)


def test_validate_and_stretch_mid_motion(benchmark: BenchmarkFixture) -> None:
    """The same goal with stretch = true: the search, then the plan at the earliest time. It
    commits, so each round gets a fresh moving planner (set up outside the timing)."""
    cfg = PlannerConfig()
    raw = {**_TOO_SOON, "stretch": True}

    def setup() -> tuple[tuple[Planner], dict[str, Any]]:
        return (_moving(cfg),), {}

    def plan(p: Planner) -> None:
        assert p.submit(validate_goal(raw, cfg), 1000).stretched

    benchmark.pedantic(plan, setup=setup, rounds=2000)


def test_validate_and_refuse_while_fast(benchmark: BenchmarkFixture) -> None:
    """Refusal while the reference really moves (1.4 rad/s on axis 1, 40 % into a 1 s move):
    the earliest time is well above the rest-to-rest guess, so the search has to bracket."""
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, -1.0, -0.5], "arrive": 1.0}, 0)

    def plan() -> None:
        try:
            p.submit(validate_goal(_TOO_SOON, cfg), 400)
        except GoalError:
            pass
        else:  # pragma: no cover - the benchmark would measure the wrong path
            raise AssertionError("expected a refusal")

    benchmark(plan)
