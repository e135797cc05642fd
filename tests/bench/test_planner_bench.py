"""Planner timing (issue [P]), run by `make bench` only; timed as tests/bench/budget.py says
(per call, inputs pre-built, median, load-scaled).

Budgets (issue [P]): sampling the reference <= 5 us per cycle; validating + planning one goal
<= 200 us (accepted, refused with the earliest feasible time, or stretched to it: each is the
answer to one goal). The torque feed-forward is a per-cycle inverse-dynamics evaluation: the
model's evaluation budget, <= 10 us (issue [M]).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from budget import Load, check, median, time_calls

from gimbal_rt.model import default_params
from gimbal_rt.planner import FeedForward, GoalError, Planner, PlannerConfig, validate_goal

SAMPLE_US = 5.0
GOAL_US = 200.0
FEEDFORWARD_US = 10.0


def _moving(cfg: PlannerConfig) -> Planner:
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, 0.5], "tilt": 0.2, "arrive": 1000.0}, 0)
    return p


def _sample_bench(name: str, rate_hz: float) -> None:
    p = _moving(PlannerConfig(sample_rate_hz=rate_hz))
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    load = Load()
    us = time_calls(p.sample, [(k, q, qd, qdd) for k in range(1, 20001)], load)
    check(name, "median", median(us), SAMPLE_US, load)


def test_sample_continuous_1khz() -> None:
    """Worst case: every cycle evaluates the quintics (no hold)."""
    _sample_bench("planner_sample_1khz", 1000.0)


def test_sample_held_5hz() -> None:
    _sample_bench("planner_sample_held_5hz", 5.0)


def test_validate_and_plan_mid_motion() -> None:
    """The expensive path: the reference moves, so two blended quintics with exact peaks."""
    cfg = PlannerConfig()
    p = _moving(cfg)
    raw = {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 10.0}
    load = Load()
    us = time_calls(lambda k: p.submit(validate_goal(raw, cfg), k),
                    [(k,) for k in range(1000, 4000)], load, warmup=100)
    check("planner_validate_and_plan_mid_motion", "median", median(us), GOAL_US, load)


def _fresh_bench(name: str, make: Any, raw: dict[str, Any], k: int) -> None:
    """Each round on a fresh planner built before the clock is read (submitting commits)."""
    cfg = PlannerConfig()
    planners = [(make(cfg),) for _ in range(2100)]

    def plan(p: Planner) -> None:
        info = p.submit(validate_goal(raw, cfg), k)
        if info.stretched != bool(raw.get("stretch")):  # the wrong path would be timed
            raise AssertionError(f"stretched {info.stretched}, asked {raw.get('stretch')}")

    load = Load()
    us = time_calls(plan, planners, load, warmup=100)
    check(name, "median", median(us), GOAL_US, load)


def test_validate_and_plan_at_rest() -> None:
    """From rest (closed-form limits)."""
    _fresh_bench("planner_validate_and_plan_at_rest", lambda cfg: Planner(cfg, [0.0, 0.0, 0.0]),
                 {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 10.0}, 0)


def test_feedforward() -> None:
    ff = FeedForward(default_params())
    q, qd, qdd, out = np.array([0.3, -0.4, 0.1]), np.full(3, 0.2), np.full(3, 0.5), np.zeros(3)
    load = Load()
    us = time_calls(ff.compute, [(q, qd, qdd, out)] * 20000, load)
    check("planner_feedforward", "median", median(us), FEEDFORWARD_US, load)


_TOO_SOON = {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 0.05}


def _refuse(p: Planner, cfg: PlannerConfig, k: int) -> None:
    try:
        p.submit(validate_goal(_TOO_SOON, cfg), k)
    except GoalError:
        return
    raise AssertionError("expected a refusal")  # the benchmark would time the wrong path


def test_validate_and_refuse_mid_motion() -> None:
    """A goal too soon for the limits while moving: refused with the earliest feasible arrive
    time, which needs the search over durations (nothing changes, so one planner serves)."""
    cfg = PlannerConfig()
    p = _moving(cfg)
    load = Load()
    us = time_calls(_refuse, [(p, cfg, k) for k in range(1000, 4000)], load, warmup=100)
    check("planner_validate_and_refuse_mid_motion", "median", median(us), GOAL_US, load)


def test_validate_and_stretch_mid_motion() -> None:
    """The same goal with stretch = true: the search, then the plan at the earliest time."""
    _fresh_bench("planner_validate_and_stretch_mid_motion", _moving,
                 {**_TOO_SOON, "stretch": True}, 1000)


def test_validate_and_refuse_while_fast() -> None:
    """Refusal while the reference really moves (1.4 rad/s on axis 1, 40 % into a 1 s move):
    the earliest time is well above the rest-to-rest guess, so the search has to bracket."""
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, -1.0, -0.5], "arrive": 1.0}, 0)
    load = Load()
    us = time_calls(_refuse, [(p, cfg, 400)] * 3000, load, warmup=100)
    check("planner_validate_and_refuse_while_fast", "median", median(us), GOAL_US, load)
