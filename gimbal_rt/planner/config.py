"""Planner configuration: joint ranges, per-axis limits, sampling, horizons (frozen, validated).

Owns :class:`PlannerConfig` and the derivation of its default limits from the actuator
(Harmonic Drive FHA-11C-50, thesis Section 1.1; datasheet values in thesis-values.toml) and the
model's inertias. Must not plan or hold state.

Default limits, per axis:
- speed: 120 rpm at the output (datasheet maximum) = 4 pi rad/s;
- acceleration: what the rated peak torque 8.3 N m can give the worst-case inertia after
  holding the worst-case gravity load, a_max = (8.3 - max_q |g_i(q)|) / max_q B_ii(q).
  With the shipped parameters: [82.2, 381.0, 4450.9] rad/s^2 (derive_accel_limits); the
  defaults below are those values rounded down to 3 significant figures, and
  tests/test_planner_config.py checks them against the model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = [
    "PlannerConfig",
    "FHA_MAX_TORQUE_NM",
    "FHA_MAX_SPEED_RPM",
    "derive_accel_limits",
    "DEFAULT_MAX_VELOCITY",
    "DEFAULT_MAX_ACCELERATION",
]

FHA_MAX_TORQUE_NM = 8.3
FHA_MAX_SPEED_RPM = 120.0

DEFAULT_MAX_VELOCITY = (FHA_MAX_SPEED_RPM * 2.0 * math.pi / 60.0,) * 3
DEFAULT_MAX_ACCELERATION = (82.2, 381.0, 4450.0)

Range = tuple[float, float]
Triple = tuple[float, float, float]


def derive_accel_limits(
    params: Any = None, max_torque_nm: float = FHA_MAX_TORQUE_NM, grid: int = 145
) -> Triple:
    """a_max_i = (tau_max - max |g_i(q)|) / max B_ii(q) over q2, q3 in [-pi, pi] (B, g: Eq 2.6,
    2.16-2.18; neither depends on q1). A grid of ``grid`` points per axis (2.5 deg spacing)."""
    from gimbal_rt.model import gravity_torque, mass_matrix

    b_max = np.zeros(3)
    g_max = np.zeros(3)
    for q2 in np.linspace(-math.pi, math.pi, grid):
        for q3 in np.linspace(-math.pi, math.pi, grid):
            q = np.array([0.0, q2, q3])
            b_max = np.maximum(b_max, np.diag(mass_matrix(q, params)))
            g_max = np.maximum(g_max, np.abs(gravity_torque(q, params)))
    a = (max_torque_nm - g_max) / b_max
    return (float(a[0]), float(a[1]), float(a[2]))


def _triple(name: str, value: Any, positive: bool = True) -> Triple:
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"PlannerConfig.{name}: expected 3 numbers, got {value!r}") from None
    if len(vals) != 3:
        raise ValueError(f"PlannerConfig.{name}: expected 3 numbers, got {len(vals)}")
    for i, v in enumerate(vals):
        if not math.isfinite(v) or (positive and v <= 0.0):
            raise ValueError(f"PlannerConfig.{name}[{i}]: must be finite and > 0, got {v}")
    return (vals[0], vals[1], vals[2])


def _range(name: str, value: Any) -> Range:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"PlannerConfig.{name}: expected [min, max], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"PlannerConfig.{name}: need finite min < max, got [{lo}, {hi}]")
    return (lo, hi)


@dataclass(frozen=True)
class PlannerConfig:
    """Everything the planner is allowed to do. Angles in rad, times in s, SI throughout.

    ``sample_rate_hz``: rate at which the reference handed to the controller changes (zero-order
    hold in between, thesis Section 4.3); ``1 / dt`` means the continuous curve. It must divide
    the cycle rate. ``blend_s``: a goal that arrives while the reference moves is reached in two
    C2-joined quintics: one of at most ``blend_s`` (and at most half the move) that takes the
    current motion onto the rest-to-rest curve to the new target, then the rest of that curve.
    Without it (0) a single Eq 4.18 quintic keeps the old velocity for a long while and overshoots
    by about 0.2 v0 T. ``horizon_s``: the longest accepted ``arrive``.
    """

    dt: float = 1e-3
    sample_rate_hz: float = 1000.0
    joint_ranges: tuple[Range, Range, Range] = (
        (-2.0 * math.pi, 2.0 * math.pi),
        (-math.pi, math.pi),
        (-math.pi, math.pi),
    )
    max_velocity: Triple = DEFAULT_MAX_VELOCITY
    max_acceleration: Triple = DEFAULT_MAX_ACCELERATION
    tilt_range: Range = (-math.pi / 2, math.pi / 2)
    horizon_s: float = 3600.0
    target_min_norm: float = 1e-3
    target_max_norm: float = 1e7
    blend_s: float = 2.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("dt", "sample_rate_hz", "horizon_s", "target_min_norm", "target_max_norm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"PlannerConfig.{name}: must be a finite number > 0, got {v!r}")
            set_(self, name, float(v))
        if isinstance(self.blend_s, bool) or not isinstance(self.blend_s, int | float) \
                or not math.isfinite(self.blend_s) or self.blend_s < 0:
            raise ValueError(f"PlannerConfig.blend_s: must be a finite number >= 0, "
                             f"got {self.blend_s!r}")
        set_(self, "blend_s", float(self.blend_s))
        if self.target_min_norm >= self.target_max_norm:
            raise ValueError("PlannerConfig.target_min_norm: must be < target_max_norm")
        if self.sample_rate_hz * self.dt > 1.0 + 1e-12:
            raise ValueError(f"PlannerConfig.sample_rate_hz: {self.sample_rate_hz} Hz is faster "
                             f"than the cycle rate {1.0 / self.dt:g} Hz")
        m = 1.0 / (self.sample_rate_hz * self.dt)
        if abs(m - round(m)) > 1e-9 * m:
            raise ValueError(f"PlannerConfig.sample_rate_hz: {self.sample_rate_hz} Hz does not "
                             f"divide the cycle rate {1.0 / self.dt:g} Hz")
        try:
            ranges = tuple(self.joint_ranges)
        except TypeError:
            raise ValueError("PlannerConfig.joint_ranges: expected 3 [min, max] pairs") from None
        if len(ranges) != 3:
            raise ValueError("PlannerConfig.joint_ranges: expected 3 [min, max] pairs")
        jr = tuple(_range(f"joint_ranges[{i}]", r) for i, r in enumerate(ranges))
        set_(self, "joint_ranges", jr)
        set_(self, "max_velocity", _triple("max_velocity", self.max_velocity))
        set_(self, "max_acceleration", _triple("max_acceleration", self.max_acceleration))
        tr = _range("tilt_range", self.tilt_range)
        set_(self, "tilt_range", tr)
        lo3, hi3 = jr[2]
        if -tr[1] < lo3 or -tr[0] > hi3:
            raise ValueError("PlannerConfig.tilt_range: q3 = -tilt must stay inside "
                             f"joint_ranges[2] = [{lo3}, {hi3}]")

    @property
    def hold_cycles(self) -> int:
        """Cycles each reference sample is held (1 = continuous)."""
        return max(1, round(1.0 / (self.sample_rate_hz * self.dt)))

    @classmethod
    def from_mapping(cls, obj: Mapping[str, Any], where: str = "planner") -> PlannerConfig:
        """Build from a TOML/JSON table; unknown keys are an error naming them."""
        if not isinstance(obj, Mapping):
            raise ValueError(f"{where}: expected a table")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(obj) - known)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(known))})")
        try:
            return cls(**dict(obj))
        except ValueError as exc:
            raise ValueError(str(exc).replace("PlannerConfig.", f"{where}.")) from None
