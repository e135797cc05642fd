"""High-level planner (thesis ch. 4): goals in the world frame to a C2 joint reference.

Public API (the busless runner and the zenoh goal handler call exactly this):

    cfg = PlannerConfig(...)            # frozen, validated
    goal = validate_goal(obj, cfg)      # Mapping -> Goal, or GoalError naming the field
    p = Planner(cfg, q0)                # reference starts at rest at q0
    info = p.submit(goal, k)            # GoalInfo, or GoalError with nothing changed
    p.sample(k, q_ref, qd_ref, qdd_ref) # fills preallocated (3,) arrays, zero-order hold

plus :class:`FeedForward` / :func:`feedforward_torque` for the optional torque feed-forward.
Must not import the controller, the bus or anything under gimbal_rt.sim.
"""

from gimbal_rt.planner.config import (
    DEFAULT_MAX_ACCELERATION,
    DEFAULT_MAX_VELOCITY,
    PlannerConfig,
    derive_accel_limits,
)
from gimbal_rt.planner.feedforward import FeedForward, feedforward_torque
from gimbal_rt.planner.goals import Goal, GoalError, validate_goal
from gimbal_rt.planner.ik import azimuth_elevation, nearest_wrap, pointing_ik
from gimbal_rt.planner.planner import GoalInfo, Planner

__all__ = [
    "DEFAULT_MAX_ACCELERATION", "DEFAULT_MAX_VELOCITY", "FeedForward", "Goal", "GoalError",
    "GoalInfo", "Planner", "PlannerConfig", "azimuth_elevation", "derive_accel_limits",
    "feedforward_torque", "nearest_wrap", "pointing_ik", "validate_goal",
]
