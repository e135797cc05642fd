"""Goals: what a pointing request is, and its validation (shared by scenario files and zenoh).

Owns :class:`Goal`, :class:`GoalError` and :func:`validate_goal`, which turns a parsed mapping
(TOML table or JSON object) into a Goal or raises a GoalError whose message starts with the
offending field. Validation needs only the configuration, never the planner's state: checks that
depend on the current motion (limits, queue order) are the planner's. Must not plan.

Fields (docs/design.md "Scenario file" / "zenoh"):
- ``target``: [x, y, z], the point to look at in the world frame of Table 4.1 (z up), m;
- ``tilt``: image rotation, rad (default 0; q3 = -tilt, Eq 4.5);
- ``arrive``: seconds after receipt when the camera must point at the target (required);
- ``queue``: false replaces the current motion and queue, true appends (default false);
- ``stretch``: if the limits forbid ``arrive``, arrive as early as they allow instead of
  refusing (default false);
- ``id``: optional string echoed in acknowledgements, at most ``ID_MAX`` characters.

Whatever a field holds (a huge int, a non-finite float, an object of any type), the outcome
is a Goal or a GoalError naming the field: OverflowError, TypeError and ValueError of a
conversion never escape, and the text of a refusal quotes a value only shortened
(``QUOTE_MAX`` characters), so no refusal carries a payload's bulk.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from gimbal_rt.planner.config import PlannerConfig

__all__ = ["Goal", "GoalError", "validate_goal", "GOAL_FIELDS", "ID_MAX", "QUOTE_MAX"]

GOAL_FIELDS = ("target", "tilt", "arrive", "queue", "stretch", "id")
ID_MAX = 64  # characters of a goal's id (it is echoed in every event about the goal)
QUOTE_MAX = 40  # characters of a value quoted in a refusal


def _quote(v: Any) -> str:
    """``repr(v)`` shortened to QUOTE_MAX characters (a refusal must not echo a payload)."""
    if isinstance(v, str | bytes) and len(v) > QUOTE_MAX:
        v = v[:QUOTE_MAX]  # repr of the head only: never the whole of a long string
    try:
        text = repr(v)
    except (RecursionError, ValueError):  # a deep structure, an int of too many digits
        text = f"<{type(v).__name__}>"
    return text if len(text) <= QUOTE_MAX else text[:QUOTE_MAX - 3] + "..."


def _float(key: str, v: Any, what: str = "") -> float:
    """``v`` as a finite float, else a GoalError naming ``key`` (``what``: "component i ")."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise GoalError(key, f"{what}expected a number, got {type(v).__name__} "
                        f"{_quote(v)}")
    try:
        f = float(v)
    except (OverflowError, TypeError, ValueError):  # an int beyond the float range
        raise GoalError(key, f"{what}is beyond the float range (|x| > 1.8e308)") from None
    if math.isnan(f) and not what:
        raise GoalError(key, "is not a number (NaN)")
    if not math.isfinite(f):
        raise GoalError(key, f"{what}must be finite, got {f}")
    return f


class GoalError(ValueError):
    """A goal that cannot be done; ``field`` names the culprit, the message says why."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class Goal:
    """A validated goal (see the module docstring for the meaning of each field)."""

    target: tuple[float, float, float]
    tilt: float
    arrive: float
    queue: bool = False
    stretch: bool = False
    id: str | None = None


def _number(obj: Mapping[str, Any], key: str, default: float | None = None) -> float:
    if key not in obj:
        if default is None:
            raise GoalError(key, "missing (required)")
        return default
    return _float(key, obj[key])


def _flag(obj: Mapping[str, Any], key: str) -> bool:
    v = obj.get(key, False)
    if not isinstance(v, bool):
        raise GoalError(key, f"expected true or false, got {type(v).__name__} {_quote(v)}")
    return v


def validate_goal(obj: Any, cfg: PlannerConfig) -> Goal:
    """Check a parsed goal against ``cfg`` and return it as a :class:`Goal`.

    Raises :class:`GoalError` (a ValueError) naming the field: unknown keys, wrong types, NaN
    or infinite numbers or ints beyond the float range, a target at the origin or absurdly near
    or far, tilt outside ``cfg.tilt_range``, ``arrive`` negative or beyond ``cfg.horizon_s``,
    an ``id`` that is not a string of at most ``ID_MAX`` characters.
    """
    if not isinstance(obj, Mapping):
        raise GoalError("goal", f"expected a table/object, got {type(obj).__name__}")
    unknown = sorted(str(k)[:QUOTE_MAX] for k in obj if k not in GOAL_FIELDS)
    if unknown:
        raise GoalError(unknown[0], f"unknown key {_quote(unknown[0])} (goal keys are: "
                        f"{', '.join(GOAL_FIELDS)})")

    if "target" not in obj:
        raise GoalError("target", "missing (required): [x, y, z] in m, world frame")
    raw = obj["target"]
    if isinstance(raw, str | bytes) or not isinstance(raw, Sequence) or len(raw) != 3:
        raise GoalError("target", f"expected [x, y, z] (3 numbers), got {_quote(raw)}")
    xyz = [_float("target", c, f"component {i} ") for i, c in enumerate(raw)]
    norm = math.hypot(*xyz)
    if norm == 0.0:
        raise GoalError("target", "is the origin, the camera's own centre: no direction to look")
    if norm < cfg.target_min_norm:
        raise GoalError("target", f"is {norm:.3g} m from the camera centre, closer than "
                        f"target_min_norm = {cfg.target_min_norm:g} m")
    if norm > cfg.target_max_norm:
        raise GoalError("target", f"is {norm:.3g} m away, farther than "
                        f"target_max_norm = {cfg.target_max_norm:g} m")

    tilt = _number(obj, "tilt", 0.0)
    lo, hi = cfg.tilt_range
    if not lo <= tilt <= hi:
        raise GoalError("tilt", f"{tilt:.4f} rad ({math.degrees(tilt):.1f} deg) is outside "
                        f"[{lo:.4f}, {hi:.4f}] rad")

    arrive = _number(obj, "arrive")
    if arrive < 0.0:
        raise GoalError("arrive", f"{arrive:g} s is in the past (seconds after receipt, >= 0)")
    if arrive > cfg.horizon_s:
        raise GoalError("arrive", f"{arrive:g} s is beyond the planning horizon "
                        f"{cfg.horizon_s:g} s")

    goal_id = obj.get("id")
    if goal_id is not None and not isinstance(goal_id, str):
        raise GoalError("id", f"expected a string, got {type(goal_id).__name__}")
    if goal_id is not None and len(goal_id) > ID_MAX:
        raise GoalError("id", f"{len(goal_id)} characters, over the {ID_MAX} limit")

    return Goal(
        target=(xyz[0], xyz[1], xyz[2]),
        tilt=tilt,
        arrive=arrive,
        queue=_flag(obj, "queue"),
        stretch=_flag(obj, "stretch"),
        id=goal_id,
    )
