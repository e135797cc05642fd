"""Planner: C2 continuity across goal changes, limits, queueing, validation, sampling."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gimbal_rt.model import optical_axis
from gimbal_rt.planner import Goal, GoalError, Planner, PlannerConfig, validate_goal

# Tight limits so that random goals hit them often (refusals and stretches get exercised).
TIGHT = PlannerConfig(max_velocity=(1.5, 1.0, 3.0), max_acceleration=(2.0, 1.5, 8.0),
                      horizon_s=20.0)

component = st.floats(-5.0, 5.0, allow_nan=False).filter(lambda c: abs(c) > 1e-3)
goal_st = st.fixed_dictionaries({
    "target": st.tuples(component, component, component).map(list),
    "tilt": st.floats(-1.5, 1.5),
    "arrive": st.floats(0.0, 6.0),
    "queue": st.booleans(),
    "stretch": st.booleans(),
})
events_st = st.lists(st.tuples(st.integers(0, 2500), goal_st), min_size=1, max_size=6)


def _states(p: Planner, k0: int, k1: int) -> np.ndarray:
    return np.array([p.state(k) for k in range(k0, k1)]).reshape(-1, 9)


def _jerk_bound(p: Planner) -> float:
    """Largest |jerk| of any planned segment (the third derivative is a quadratic in tau)."""
    worst = 0.0
    for seg in p.segments:
        t = seg.duration
        for a, b, c, *_ in seg.coeffs:
            cands = [0.0, 1.0] + ([-b / (5.0 * a)] if a != 0.0 else [])
            for x in cands:
                if 0.0 <= x <= 1.0:
                    worst = max(worst, abs(60 * a * x * x + 24 * b * x + 6 * c) / t**3)
    return worst


def _run(events: list[tuple[int, dict[str, Any]]], cfg: PlannerConfig
         ) -> tuple[np.ndarray, float, list[tuple[int, Any]]]:
    """Submit the events (delay, goal) in order; return the per-cycle states, the largest jerk
    of any segment ever planned, and (cycle, info or error) per goal."""
    p = Planner(cfg, [0.0, 0.0, 0.0])
    k = 0
    states: list[np.ndarray] = []
    jerk = 0.0
    outcomes: list[tuple[int, Any]] = []
    for delay, raw in events:
        states.append(_states(p, k, k + delay))
        k += delay
        before = p.state(k)
        try:
            info = p.submit(validate_goal(raw, cfg), k)
        except GoalError as exc:
            outcomes.append((k, exc))
            assert p.state(k) == before
            continue
        outcomes.append((k, info))
        after = p.state(k)
        # Eq 4.18: the new motion starts from the reference's position, velocity, acceleration.
        np.testing.assert_allclose(after, before, rtol=1e-9, atol=1e-9)
        jerk = max(jerk, _jerk_bound(p))
    states.append(_states(p, k, max(k, p.k_end) + 2))
    return np.concatenate(states), jerk, outcomes


@given(events=events_st)
def test_reference_is_c2_and_within_limits_across_random_goals(
        events: list[tuple[int, dict[str, Any]]]) -> None:
    cfg = TIGHT
    s, jerk, outcomes = _run(events, cfg)
    q, qd, qdd = s[:, 0:3], s[:, 3:6], s[:, 6:9]
    dt = cfg.dt
    vmax = np.array(cfg.max_velocity)
    amax = np.array(cfg.max_acceleration)
    # Limits: never exceeded by an accepted goal, at any cycle.
    assert np.all(np.abs(qd) <= vmax * (1 + 1e-9))
    assert np.all(np.abs(qdd) <= amax * (1 + 1e-9))
    for i, (lo, hi) in enumerate(cfg.joint_ranges):
        assert np.all((q[:, i] >= lo - 1e-9) & (q[:, i] <= hi + 1e-9))
    # C2: position, velocity and acceleration move by no more than their derivative's bound
    # allows in one cycle (a jump anywhere, in particular at a goal change, would show here).
    assert np.all(np.abs(np.diff(q, axis=0)) <= vmax * dt * (1 + 1e-6) + 1e-12)
    assert np.all(np.abs(np.diff(qd, axis=0)) <= amax * dt * (1 + 1e-6) + 1e-12)
    assert np.all(np.abs(np.diff(qdd, axis=0)) <= jerk * dt * (1 + 1e-6) + 1e-9)
    # Accepted goals are reached at their arrive cycle, pointing at the target, at rest,
    # unless a later goal replaced them first.
    for j, (_k, out) in enumerate(outcomes):
        if isinstance(out, GoalError):
            continue
        replaced = any(not ev[1]["queue"] and kk < out.k_arrive and not isinstance(o, GoalError)
                       for (kk, o), ev in zip(outcomes[j + 1:], events[j + 1:], strict=True))
        if replaced or out.k_arrive >= len(s):
            continue
        st_arr = s[out.k_arrive]
        target = np.array(events[j][1]["target"])
        axis = optical_axis(st_arr[0:3])
        err = math.atan2(np.linalg.norm(np.cross(axis, target)), float(axis @ target))
        assert err < 1e-9
        assert np.all(np.abs(st_arr[3:9]) < 1e-9)


def test_mid_motion_goal_is_c2_and_overshoots_less_with_blending() -> None:
    """A reversal mid-motion: C2 either way; blending caps the drift in the old direction."""
    excursions = {}
    for blend in (0.0, 2.0):
        cfg = PlannerConfig(blend_s=blend)
        p = Planner(cfg, [0.0, 0.0, 0.0])
        p.submit(validate_goal({"target": [0.0, -1.0, 0.0], "arrive": 10.0}, cfg), 0)
        k = 5000  # half way: q1 moving at its peak speed towards +pi/2
        assert p.state(k)[3] > 0.2
        info = p.submit(validate_goal({"target": [1.0, 0.0, 0.0], "arrive": 10.0}, cfg), k)
        assert info.segments == (2 if blend else 1)
        s = _states(p, k, info.k_arrive + 1)
        excursions[blend] = s[:, 0].max() - s[0, 0]
        assert abs(s[-1, 0]) < 1e-12 and abs(s[-1, 3]) < 1e-12
    # Single Eq 4.18 quintic: drift ~ 0.2 v0 T = 0.2 * 0.29 * 10 ~ 0.58 rad; blended: < 0.1.
    assert excursions[0.0] > 0.4
    assert excursions[2.0] < 0.15


def test_queue_runs_goals_in_order_and_replace_drops_the_queue() -> None:
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    a = p.submit({"target": [1.0, 1.0, 0.0], "arrive": 10.0, "queue": True}, 0)
    b = p.submit({"target": [0.0, 1.0, 1.0], "arrive": 20.0, "queue": True}, 0)
    assert (a.k_start, a.k_arrive, b.k_start, b.k_arrive) == (0, 10000, 10000, 20000)
    assert p.state(10000)[0:3] == pytest.approx(a.q_target)
    # A queued goal that would arrive before the queue ahead of it ends is refused, untouched.
    with pytest.raises(GoalError, match=r"^arrive: .*queued behind motion") as err:
        p.submit({"target": [1.0, 0.0, 0.0], "arrive": 15.0, "queue": True}, 0)
    assert err.value.field == "arrive"
    assert len(p.segments) == 2
    # A replacing goal at 12 s drops the rest of the queue.
    c = p.submit({"target": [1.0, 0.0, 0.0], "arrive": 5.0}, 12000)
    assert c.k_arrive == 17000 and p.k_end == 17000
    assert p.state(20000)[0:3] == pytest.approx(c.q_target)


def test_arrive_zero_is_a_no_op_only_when_already_there() -> None:
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    info = p.submit({"target": [3.0, 0.0, 0.0], "arrive": 0.0}, 10)
    assert info.k_arrive == 10 and info.segments == 0
    with pytest.raises(GoalError, match="earliest feasible arrive"):
        p.submit({"target": [0.0, 3.0, 0.0], "arrive": 0.0}, 10)


def _setup(cfg: PlannerConfig, moving: bool) -> tuple[Planner, int]:
    p = Planner(cfg, [0.0, 0.0, 0.0])
    if not moving:
        return p, 0
    p.submit({"target": [1.0, -1.0, -0.5], "arrive": 5.0}, 0)
    return p, 1700


@pytest.mark.parametrize("moving", [False, True])
def test_too_soon_is_refused_with_an_earliest_time_that_works(moving: bool) -> None:
    cfg = TIGHT
    goal = {"target": [-1.0, 0.2, 0.3], "arrive": 0.5}
    p, k = _setup(cfg, moving)
    before = p.segments
    with pytest.raises(GoalError) as err:
        p.submit(goal, k)
    msg = str(err.value)
    assert msg.startswith("arrive: ") and "limit" in msg and "stretch" in msg
    assert p.segments == before  # nothing changed
    m = re.search(r"earliest feasible arrive is ([0-9.]+) s", msg)
    assert m is not None
    earliest = float(m.group(1))
    # The suggested time is accepted, 2 ms earlier is not (the message rounds up to 1 ms).
    _setup(cfg, moving)[0].submit({**goal, "arrive": earliest}, k)
    with pytest.raises(GoalError):
        _setup(cfg, moving)[0].submit({**goal, "arrive": earliest - 2e-3}, k)
    # stretch = true arrives at that time instead of refusing.
    info = p.submit({**goal, "stretch": True}, k)
    assert info.stretched and abs(info.t_arrive - k * cfg.dt - earliest) < 1.5e-3


INVALID: list[tuple[str, Any]] = [
    ("target", {"arrive": 1.0}),
    ("target", {"target": "1,2,3", "arrive": 1.0}),
    ("target", {"target": [1.0, 2.0], "arrive": 1.0}),
    ("target", {"target": [1.0, "a", 0.0], "arrive": 1.0}),
    ("target", {"target": [1.0, True, 0.0], "arrive": 1.0}),
    ("target", {"target": [math.nan, 0.0, 0.0], "arrive": 1.0}),
    ("target", {"target": [math.inf, 0.0, 0.0], "arrive": 1.0}),
    ("target", {"target": [0.0, 0.0, 0.0], "arrive": 1.0}),
    ("target", {"target": [1e-5, 0.0, 0.0], "arrive": 1.0}),
    ("target", {"target": [1e9, 0.0, 0.0], "arrive": 1.0}),
    ("tilt", {"target": [1.0, 0.0, 0.0], "tilt": 2.0, "arrive": 1.0}),
    ("tilt", {"target": [1.0, 0.0, 0.0], "tilt": "0", "arrive": 1.0}),
    ("tilt", {"target": [1.0, 0.0, 0.0], "tilt": math.nan, "arrive": 1.0}),
    ("arrive", {"target": [1.0, 0.0, 0.0]}),
    ("arrive", {"target": [1.0, 0.0, 0.0], "arrive": -0.1}),
    ("arrive", {"target": [1.0, 0.0, 0.0], "arrive": math.nan}),
    ("arrive", {"target": [1.0, 0.0, 0.0], "arrive": math.inf}),
    ("arrive", {"target": [1.0, 0.0, 0.0], "arrive": 1e6}),
    ("arrive", {"target": [1.0, 0.0, 0.0], "arrive": None}),
    ("arrive", {"target": [-1.0, 1.0, 0.0], "arrive": 0.05}),  # too soon for the limits
    ("queue", {"target": [1.0, 0.0, 0.0], "arrive": 1.0, "queue": "yes"}),
    ("stretch", {"target": [1.0, 0.0, 0.0], "arrive": 1.0, "stretch": 1}),
    ("id", {"target": [1.0, 0.0, 0.0], "arrive": 1.0, "id": 7}),
    ("speed", {"target": [1.0, 0.0, 0.0], "arrive": 1.0, "speed": 3}),
    ("goal", [1.0, 0.0, 0.0]),
]


@pytest.mark.parametrize(("field", "raw"), INVALID)
@pytest.mark.parametrize("mid_motion", [False, True])
def test_invalid_goal_is_refused_naming_the_field_and_changes_nothing(
        field: str, raw: Any, mid_motion: bool) -> None:
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    twin = Planner(cfg, [0.0, 0.0, 0.0])
    k = 0
    if mid_motion:
        for x in (p, twin):
            x.submit({"target": [1.0, 1.0, 0.5], "arrive": 4.0}, 0)
            x.submit({"target": [0.0, 1.0, 0.0], "arrive": 8.0, "queue": True}, 0)
        k = 2345
    with pytest.raises(GoalError) as err:
        p.submit(raw, k)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert isinstance(err.value, ValueError)
    assert _states(p, k, 9000).tobytes() == _states(twin, k, 9000).tobytes()


@given(raw=st.dictionaries(st.sampled_from(["target", "tilt", "arrive", "queue", "stretch"]),
                           st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9),
                                     st.floats(), st.text(max_size=3),
                                     st.lists(st.floats(), max_size=4))))
def test_validation_either_returns_a_sane_goal_or_names_a_field(raw: dict[str, Any]) -> None:
    cfg = PlannerConfig()
    try:
        goal = validate_goal(raw, cfg)
    except GoalError as exc:
        assert exc.field in raw or exc.field in ("target", "arrive")
        return
    assert isinstance(goal, Goal)
    assert all(math.isfinite(c) for c in goal.target)
    assert cfg.target_min_norm <= math.hypot(*goal.target) <= cfg.target_max_norm
    assert 0.0 <= goal.arrive <= cfg.horizon_s and math.isfinite(goal.tilt)


def test_zero_order_hold_at_5_hz() -> None:
    cfg = PlannerConfig(sample_rate_hz=5.0)
    assert cfg.hold_cycles == 200
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, 0.0], "arrive": 10.0}, 0)
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    seen = []
    for k in range(0, 1000):
        p.sample(k, q, qd, qdd)
        seen.append(np.concatenate([q, qd, qdd]))
        held = p.state(k - k % 200)
        assert tuple(np.concatenate([q, qd, qdd])) == held
    assert len({tuple(x) for x in seen}) == 5  # five distinct samples in one second
    # At 1 kHz the sample is the continuous curve itself.
    p1 = Planner(PlannerConfig(), [0.0, 0.0, 0.0])
    p1.submit({"target": [1.0, 1.0, 0.0], "arrive": 10.0}, 0)
    p1.sample(1234, q, qd, qdd)
    assert tuple(np.concatenate([q, qd, qdd])) == p1.state(1234)


def test_goal_mid_hold_interval_plans_from_the_continuous_curve() -> None:
    cfg = PlannerConfig(sample_rate_hz=5.0)
    p = Planner(cfg, [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, 0.0], "arrive": 10.0}, 0)
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    for k in range(0, 3051):
        p.sample(k, q, qd, qdd)
    held_before = q.copy()
    curve = p.state(3050)
    info = p.submit({"target": [1.0, -1.0, 0.0], "arrive": 10.0}, 3050)
    assert info.k_start == 3050 and p.state(3050) == pytest.approx(curve, abs=1e-12)
    p.sample(3100, q, qd, qdd)  # still inside the hold interval started at 3000
    assert np.array_equal(q, held_before)
    p.sample(3200, q, qd, qdd)
    assert tuple(q) == p.state(3200)[0:3]


def test_sample_does_not_allocate_arrays() -> None:
    p = Planner(PlannerConfig(), [0.0, 0.0, 0.0])
    p.submit({"target": [1.0, 1.0, 0.0], "arrive": 10.0}, 0)
    q, qd, qdd = np.zeros(3), np.zeros(3), np.zeros(3)
    ids = (id(q), id(qd), id(qdd))
    for k in range(100):
        p.sample(k, q, qd, qdd)
    assert (id(q), id(qd), id(qdd)) == ids


def test_table_4_2_waypoints_are_reached_at_their_times() -> None:
    cfg = PlannerConfig()
    p = Planner(cfg, [0.0, 0.0, 0.0])
    wps = [((1, 1, 0), 10.0), ((0, 1, 1), 20.0), ((1, 1, 1), 30.0), ((-1, -1, 1), 45.0)]
    for target, t in wps:
        info = p.submit({"target": list(target), "arrive": t, "queue": True}, 0)
        s = p.state(info.k_arrive)
        axis = optical_axis(s[0:3])
        assert np.dot(axis, target) / np.linalg.norm(target) == pytest.approx(1.0, abs=1e-12)
    assert p.k_end == 45000


def test_start_outside_joint_range_is_refused() -> None:
    with pytest.raises(ValueError, match=r"q0\[0\]"):
        Planner(PlannerConfig(), [7.0, 0.0, 0.0])


def test_time_cannot_run_backwards() -> None:
    p = Planner(PlannerConfig(), [0.0, 0.0, 0.0])
    p.sample(100, np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="time runs forward"):
        p.submit({"target": [1.0, 0.0, 0.0], "arrive": 1.0}, 50)


any_value = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(),
                      st.text(max_size=3), st.lists(st.floats(-1e9, 1e9), max_size=4))


@given(raw=st.dictionaries(st.sampled_from(["target", "tilt", "arrive", "queue", "stretch", "x"]),
                           any_value),
       k=st.integers(0, 9000))
def test_any_refused_goal_leaves_the_motion_bit_for_bit_unchanged(raw: dict[str, Any],
                                                                   k: int) -> None:
    cfg = TIGHT
    p = Planner(cfg, [0.0, 0.0, 0.0])
    twin = Planner(cfg, [0.0, 0.0, 0.0])
    for x in (p, twin):
        x.submit({"target": [1.0, 1.0, 0.5], "arrive": 4.0}, 0)
        x.submit({"target": [0.0, 1.0, 0.0], "arrive": 8.0, "queue": True}, 0)
    try:
        p.submit(raw, k)
    except GoalError as exc:
        assert str(exc).startswith(f"{exc.field}: ")
        probe = range(k, 12000, 7)
        assert [p.state(j) for j in probe] == [twin.state(j) for j in probe]


# Mid-motion refusals where feasibility alternates with the duration's parity right at the edge
# (the blend joins at n // 2): n feasible, n + 1 not, n + 2 feasible. The earliest time given
# must be the first feasible one, so that 1 ms and 2 ms earlier are both refused.
PARITY_EDGE: list[tuple[bool, dict[str, Any], int, dict[str, Any]]] = [
    (True, {"target": [-1.5954832336210911, 0.07542097328584951, -4.709276769432798],
            "arrive": 2.375941326128814, "stretch": True}, 905,
     {"target": [0.6277553091501851, 4.0680626118750425, -3.153996559506292],
      "tilt": -0.2666735588193898, "arrive": 0.7279602186359784}),
    (True, {"target": [-2.916310803027675, -0.9967934345009697, -0.3408049700155038],
            "arrive": 2.861104521643755, "stretch": True}, 566,
     {"target": [4.914186758496474, -1.7005604407460284, -3.1952139880175903],
      "tilt": 1.2353182451769893, "arrive": 0.6172218958307907}),
    # A real mid-motion refusal under the default limits (1.4 rad/s on axis 1).
    (False, {"target": [1.0, -1.0, -0.5], "arrive": 1.0}, 400,
     {"target": [-1.0, 0.5, 0.3], "tilt": 0.1, "arrive": 0.05}),
]


@pytest.mark.parametrize(("tight", "first", "k", "goal"), PARITY_EDGE)
def test_mid_motion_earliest_is_the_first_feasible_cycle(
        tight: bool, first: dict[str, Any], k: int, goal: dict[str, Any]) -> None:
    cfg = TIGHT if tight else PlannerConfig()

    def fresh() -> Planner:
        p = Planner(cfg, [0.0, 0.0, 0.0])
        p.submit(first, 0)
        return p

    p = fresh()
    assert any(p.state(k)[3:9])  # really mid-motion
    with pytest.raises(GoalError, match="earliest feasible arrive") as err:
        p.submit(goal, k)
    m = re.search(r"earliest feasible arrive is ([0-9.]+) s", str(err.value))
    assert m is not None
    earliest = float(m.group(1))
    fresh().submit({**goal, "arrive": earliest}, k)
    for back in (1e-3, 2e-3, 3e-3):
        with pytest.raises(GoalError):
            fresh().submit({**goal, "arrive": earliest - back}, k)
    info = p.submit({**goal, "stretch": True}, k)
    assert info.stretched and info.k_arrive == k + round(earliest / cfg.dt)
