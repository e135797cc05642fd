"""What the cycle runs: :class:`CycleSpec`, everything to rebuild the controller side bit for bit.

Owns the frozen description of a cycle's controller side: gains, controller configuration,
mode, feed-forward, planner configuration, start pose, the reference a scenario scripts
(setpoint steps, sines, goals at their cycle) and the health limits. ``gimbal_rt.sim`` makes one
from a Scenario (``spec_from_scenario``), the service from its configuration, replay from a
log's metadata. Must not build anything (that is gimbal_rt.cycle.cycle's).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gimbal_rt.control.controller import ControllerConfig
from gimbal_rt.model import GimbalParams
from gimbal_rt.synthesis.gains import Gains

__all__ = ["CycleSpec", "SetpointStep", "SineRef", "ScheduledGoal", "SPEC_MODES"]

SPEC_MODES = ("lpv", "lpv-ftc", "drive-pid")

Triple = tuple[float, float, float]


@dataclass(frozen=True)
class SetpointStep:
    """From cycle ``k`` on, the joint reference is ``q`` (rad) (bypasses the planner)."""

    k: int
    q: Triple


@dataclass(frozen=True)
class SineRef:
    """``amplitude * sin(omega * (k - k_start) * dt + phase)`` added to joint ``axis`` (1..3)
    over cycles [k_start, k_end)."""

    axis: int
    amplitude: float
    omega: float  # rad/s
    k_start: int
    k_end: int
    phase: float = 0.0


@dataclass(frozen=True)
class ScheduledGoal:
    """A goal request (goal fields as the zenoh goal) entering the inbox at cycle ``k``."""

    k: int
    request: Mapping[str, Any]


@dataclass(frozen=True)
class CycleSpec:
    """The controller side of a cycle (validated; see the module docstring).

    ``planner``: the [planner] mapping of gimbal_rt.planner.PlannerConfig (None: no planner,
    the reference comes from ``setpoints`` / ``sines`` only, and goals are refused);
    ``q0`` / ``qd0``: where the controller and reference start (None: at the first
    measurement once the drives are enabled, the service's "hold where it is");
    ``overrun_limit``: cycles missed in a row (skipped by stalls, the late ones that ran not
    ending the run) that stop the gimbal (None: never, only counted; a cycle that ran late
    still controls: counted, never a stop); ``overrun_grace``: s after the first hold in which
    they are only counted
    (its first cycles, while the service finishes its start-up); ``params``: the model for
    the feed-forward (None: the shipped parameters).
    """

    gains: Gains
    controller: ControllerConfig
    mode: str = "lpv-ftc"
    feedforward: bool = False
    planner: Mapping[str, Any] | None = None
    q0: Triple | None = None
    qd0: Triple | None = None
    setpoints: tuple[SetpointStep, ...] = ()
    sines: tuple[SineRef, ...] = ()
    goals: tuple[ScheduledGoal, ...] = ()
    dt: float = 1e-3
    overrun_limit: int | None = 3
    overrun_grace: float = 0.0  # s after the first hold: deadline misses counted, no stop
    params: GimbalParams | None = None
    name: str = "cycle"
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in SPEC_MODES:
            raise ValueError(f"cycle mode: expected one of {', '.join(SPEC_MODES)}, got "
                             f"{self.mode!r}")
        if self.mode != "drive-pid" and self.controller.mode != self.mode:
            raise ValueError(f"cycle mode {self.mode!r} but controller.mode "
                             f"{self.controller.mode!r}")
        if not (math.isfinite(self.dt) and 0.0 < self.dt <= 1.0):
            raise ValueError(f"cycle dt: expected (0, 1] s, got {self.dt!r}")
        for name in ("q0", "qd0"):
            v = getattr(self, name)
            if v is not None and (len(v) != 3 or not all(math.isfinite(float(x)) for x in v)):
                raise ValueError(f"cycle {name}: expected 3 finite numbers, got {v!r}")
        if self.qd0 is not None and self.q0 is None:
            raise ValueError("cycle qd0: given without q0")
        lim = self.overrun_limit
        if lim is not None and (isinstance(lim, bool) or not isinstance(lim, int) or lim < 1):
            raise ValueError(f"cycle overrun_limit: expected an integer >= 1 or None, got {lim!r}")
        if not (math.isfinite(self.overrun_grace) and 0.0 <= self.overrun_grace <= 60.0):
            raise ValueError(f"cycle overrun_grace: expected 0..60 s, got {self.overrun_grace!r}")
        for s in self.sines:
            if s.axis not in (1, 2, 3):
                raise ValueError(f"cycle sine axis: expected 1..3, got {s.axis!r}")
        for name, seq in (("setpoints", self.setpoints), ("goals", self.goals)):
            ks = [x.k for x in seq]
            if ks != sorted(ks) or any(k < 0 for k in ks):
                raise ValueError(f"cycle {name}: cycles must be >= 0 and in order, got {ks}")
        if self.feedforward and self.mode == "drive-pid":
            raise ValueError("cycle feedforward: not with mode \"drive-pid\"")
