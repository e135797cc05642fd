"""Design specification of the LMI syntheses: pole regions per link, for controllers and observers.

Owns the spec data format (the ``[spec]`` table of a gains file, or a stand-alone spec TOML
given to ``gimbal-rt synth --spec``) and its validation. Must not solve anything: the
syntheses in :mod:`gimbal_rt.synthesis.design` take a :class:`DesignSpec` as input.

A pole region (thesis Eq 3.16, 3.20, 3.21) is the intersection of
- a half-plane ``Re(s) <= -alpha`` with ``alpha = 4 / settling_time`` (Appendix B: gamma = ts/4),
- a cone of half-angle ``cone_deg`` around the negative real axis (``|Im s| <= -Re s tan(cone)``),
- a half-plane ``Re(s) >= -max_pole_speed`` (the upper bound on pole speed that keeps a design
  well-defined and inside what a 1 kHz loop with one cycle of delay can realise).

An optional ``[uncertainty]`` (:class:`Uncertainty`) widens the controllers' polytopes to plants
that are not the model: inertia (b_i = 1 / B_ii over the scaled inertias), viscous friction and
link 2's gravity, each as a [low, high] factor of the model's value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gimbal_rt.model.params import read_toml

__all__ = ["LoopSpec", "DesignSpec", "Uncertainty", "SpecError", "default_spec", "spec_from_dict",
           "load_spec", "spec_to_dict", "DOMINANT_TOL"]

#: Default tolerance of the discrete check: dominant poles within 5 % of the continuous ones.
DOMINANT_TOL = 0.05


class SpecError(ValueError):
    """A design spec is malformed or self-contradictory; the message names the key."""


@dataclass(frozen=True)
class LoopSpec:
    """Pole region of one design (one link's controller or observer)."""

    settling_time: float  # s; alpha = 4 / settling_time (Appendix B)
    cone_deg: float  # half-angle of the damping cone around the negative real axis
    max_pole_speed: float  # rad/s; every pole has Re(s) >= -max_pole_speed

    @property
    def alpha(self) -> float:
        """Minimum pole speed, rad/s (Appendix B: alpha = 1 / (ts / 4))."""
        return 4.0 / self.settling_time


@dataclass(frozen=True)
class Uncertainty:
    """Factors [low, high] of the model's values the controllers must hold over (1, 1: none).

    ``inertia``: every link's inertia (so b_i over [b_i / high, b_i / low]); ``viscous``: the
    viscous friction f_v; ``gravity``: link 2's gravity stiffness theta_2 (mass x centre of mass
    over inertia). Every combination of the ends is a vertex of each controller's polytope.
    ``links``: the controllers so widened (the others keep the model's polytope).
    """

    inertia: tuple[float, float] = (1.0, 1.0)
    viscous: tuple[float, float] = (1.0, 1.0)
    gravity: tuple[float, float] = (1.0, 1.0)
    links: tuple[int, ...] = (1, 2, 3)

    @property
    def nominal(self) -> bool:
        return (self.inertia, self.viscous, self.gravity) == ((1.0, 1.0),) * 3

    def widens(self, link: int) -> bool:
        return not self.nominal and link in self.links


_UNCERTAINTY_KEYS = ("inertia", "viscous", "gravity")


_LINKS = ("link1", "link2", "link3")
_GROUPS = ("controller", "observer_full", "observer_position")


@dataclass(frozen=True)
class DesignSpec:
    """Everything the syntheses need besides the model.

    ``controller``: links 1-3 (thesis Appendix B: ts = 3, 2, 1.5 s; a 5 degree cone on every
    link, so that no link overshoots).
    ``observer_full`` (C = I) and ``observer_position`` (C = [1 0]): Appendix C settling times.
    ``link2_polytope_cone_deg``: cone of the thesis' robust link-2 position observer over the
    whole theta_2 polytope (Appendix C line 188, 45 degrees), designed for comparison only.
    ``sample_time`` and ``delay_cycles``: the fieldbus loop the discrete check models (torque
    computed from the TPDO of SYNC k takes effect at SYNC k + delay_cycles).
    ``dominant_tolerance``: how far (relative) the discrete check lets a dominant pole move.
    ``uncertainty``: the plants besides the model the controllers are designed over.
    """

    controller: tuple[LoopSpec, LoopSpec, LoopSpec]
    observer_full: tuple[LoopSpec, LoopSpec, LoopSpec]
    observer_position: tuple[LoopSpec, LoopSpec, LoopSpec]
    link2_polytope_cone_deg: float = 45.0
    sample_time: float = 1e-3
    delay_cycles: int = 1
    dominant_tolerance: float = DOMINANT_TOL
    uncertainty: Uncertainty = Uncertainty()

    def group(self, name: str) -> tuple[LoopSpec, LoopSpec, LoopSpec]:
        if name not in _GROUPS:
            raise KeyError(name)
        value: tuple[LoopSpec, LoopSpec, LoopSpec] = getattr(self, name)
        return value


def default_spec() -> DesignSpec:
    """The thesis' design targets (Appendix B and C), with the 5 degree cone on every link."""
    def loops(ts: tuple[float, float, float], cone: float, vmax: float) -> tuple[
            LoopSpec, LoopSpec, LoopSpec]:
        return (LoopSpec(ts[0], cone, vmax), LoopSpec(ts[1], cone, vmax),
                LoopSpec(ts[2], cone, vmax))

    return DesignSpec(
        controller=loops((3.0, 2.0, 1.5), 5.0, 1500.0),
        observer_full=loops((5.0, 5.0, 2.5), 5.0, 1500.0),
        observer_position=loops((2.5, 2.5, 2.5), 5.0, 1500.0),
    )


def _num(table: dict[str, Any], key: str, where: str) -> float:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SpecError(f"{where}.{key}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise SpecError(f"{where}.{key}: must be finite, got {value}")
    return value


def _loop(table: Any, where: str, base: LoopSpec) -> LoopSpec:
    if not isinstance(table, dict):
        raise SpecError(f"{where}: expected a table")
    unknown = sorted(set(table) - {"settling_time", "cone_deg", "max_pole_speed"})
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {', '.join(unknown)}")
    ts = _num(table, "settling_time", where) if "settling_time" in table else base.settling_time
    cone = _num(table, "cone_deg", where) if "cone_deg" in table else base.cone_deg
    vmax = (_num(table, "max_pole_speed", where) if "max_pole_speed" in table
            else base.max_pole_speed)
    if ts <= 0.0:
        raise SpecError(f"{where}.settling_time: must be > 0 s, got {ts}")
    if not 0.0 < cone < 90.0:
        raise SpecError(f"{where}.cone_deg: must be in (0, 90) degrees, got {cone}")
    if vmax <= 0.0:
        raise SpecError(f"{where}.max_pole_speed: must be > 0 rad/s, got {vmax}")
    # alpha > max_pole_speed is a contradiction, but it is left to the synthesis to report it
    # (with the link and vertex), so that spec files and solver results fail the same way.
    return LoopSpec(ts, cone, vmax)


def spec_from_dict(data: dict[str, Any], source: str = "spec",
                   base: DesignSpec | None = None) -> DesignSpec:
    """Validate a spec table; keys not given keep the values of ``base`` (default: the thesis').

    Layout: ``[controller.link1] settling_time = 3.0, cone_deg = 5.0, max_pole_speed = 1500.0``,
    the same for ``observer_full`` / ``observer_position``, and top-level
    ``link2_polytope_cone_deg``, ``sample_time``, ``delay_cycles``, ``dominant_tolerance``, and
    ``[uncertainty] inertia = [0.75, 1.25], viscous = [0.3, 3.0], gravity = [lo, hi], links =
    [1, 2]``.
    """
    base = base or default_spec()
    if not isinstance(data, dict):
        raise SpecError(f"{source}: expected a table")
    allowed = set(_GROUPS) | {"link2_polytope_cone_deg", "sample_time", "delay_cycles",
                              "dominant_tolerance", "uncertainty"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SpecError(f"{source}: unknown key(s) {', '.join(unknown)}")
    groups: dict[str, tuple[LoopSpec, LoopSpec, LoopSpec]] = {}
    for g in _GROUPS:
        old = base.group(g)
        table = data.get(g, {})
        if not isinstance(table, dict):
            raise SpecError(f"{source}.{g}: expected a table")
        bad = sorted(set(table) - set(_LINKS))
        if bad:
            raise SpecError(f"{source}.{g}: unknown key(s) {', '.join(bad)} "
                            "(expected link1..link3)")
        new = tuple(_loop(table.get(name, {}), f"{g}.{name}", old[i])
                    for i, name in enumerate(_LINKS))
        groups[g] = (new[0], new[1], new[2])
    poly = (_num(data, "link2_polytope_cone_deg", source) if "link2_polytope_cone_deg" in data
            else base.link2_polytope_cone_deg)
    if not 0.0 < poly < 90.0:
        raise SpecError(f"link2_polytope_cone_deg: must be in (0, 90) degrees, got {poly}")
    dt = _num(data, "sample_time", source) if "sample_time" in data else base.sample_time
    if not 0.0 < dt <= 0.1:
        raise SpecError(f"sample_time: must be in (0, 0.1] s, got {dt}")
    delay = data.get("delay_cycles", base.delay_cycles)
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= 10:
        raise SpecError(f"delay_cycles: must be an integer in [0, 10], got {delay!r}")
    tol = (_num(data, "dominant_tolerance", source) if "dominant_tolerance" in data
           else base.dominant_tolerance)
    if not 0.0 < tol <= 1.0:
        raise SpecError(f"dominant_tolerance: must be in (0, 1], got {tol}")
    unc = _uncertainty(data.get("uncertainty", {}), base.uncertainty) \
        if "uncertainty" in data else base.uncertainty
    return DesignSpec(groups["controller"], groups["observer_full"], groups["observer_position"],
                      poly, dt, delay, tol, unc)


def _uncertainty(table: Any, base: Uncertainty) -> Uncertainty:
    if not isinstance(table, dict):
        raise SpecError("uncertainty: expected a table")
    unknown = sorted(set(table) - set(_UNCERTAINTY_KEYS) - {"links"})
    if unknown:
        raise SpecError(f"uncertainty: unknown key(s) {', '.join(unknown)}")
    out: dict[str, tuple[float, float]] = {}
    for key in _UNCERTAINTY_KEYS:
        if key not in table:
            out[key] = getattr(base, key)
            continue
        v = table[key]
        if (not isinstance(v, list) or len(v) != 2
                or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v)):
            raise SpecError(f"uncertainty.{key}: expected [low, high], two numbers, got {v!r}")
        lo, hi = float(v[0]), float(v[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= 1.0 <= hi <= 10.0):
            raise SpecError(f"uncertainty.{key}: expected 0 < low <= 1 <= high <= 10, got {v!r}")
        out[key] = (lo, hi)
    links = table.get("links", list(base.links))
    if (not isinstance(links, list) or not links or len(set(links)) != len(links)
            or any(isinstance(x, bool) or x not in (1, 2, 3) for x in links)):
        raise SpecError(f"uncertainty.links: expected distinct links out of 1, 2, 3, got {links!r}")
    return Uncertainty(out["inertia"], out["viscous"], out["gravity"], tuple(sorted(links)))


def spec_to_dict(spec: DesignSpec) -> dict[str, Any]:
    """Inverse of :func:`spec_from_dict` (every key written but ``dominant_tolerance`` and
    ``uncertainty`` at their defaults, so that a thesis design's file stays as it was)."""
    out: dict[str, Any] = {
        "sample_time": spec.sample_time,
        "delay_cycles": spec.delay_cycles,
        "link2_polytope_cone_deg": spec.link2_polytope_cone_deg,
    }
    for g in _GROUPS:
        out[g] = {name: {"settling_time": loop.settling_time, "cone_deg": loop.cone_deg,
                         "max_pole_speed": loop.max_pole_speed}
                  for name, loop in zip(_LINKS, spec.group(g), strict=True)}
    if spec.dominant_tolerance != DOMINANT_TOL:
        out["dominant_tolerance"] = spec.dominant_tolerance
    if not spec.uncertainty.nominal:
        out["uncertainty"] = {k: list(getattr(spec.uncertainty, k))
                              for k in (*_UNCERTAINTY_KEYS, "links")}
    return out


def load_spec(path: str | Path) -> DesignSpec:
    """Load a spec TOML (keys as in :func:`spec_from_dict`, all optional)."""
    return spec_from_dict(read_toml(path, SpecError), str(path))
