"""Controller and observer gains: the data the 1 kHz loop uses, and the gains file it loads.

Usage::

    from gimbal_rt.synthesis.gains import default_gains, load_gains

    g = default_gains(params)                 # shipped file if its hash matches, else synthesised
    k1, k3 = g.controller.k1, g.controller.k3 # (3,) arrays, u = K @ [q, qd, xi] (Eq 3.14)
    out = np.empty(3)
    g.controller.k2_into(q2, out)             # Eq 3.23-3.24 / App. B.2, no array allocated
    k_q, k_qd, k_xi = g.controller.k2_floats(q2)   # the same as three floats
    obs = g.observer.link(2)                  # ObserverLink: .a (2x2), .b, .gravity_input,
                                              # .l_full (2x2, C = I), .l_position (2,, C = [1 0])
    g = load_gains("gains.toml", params)      # GainsError if malformed or from other parameters

Conventions (fixed with the control helper):
- controller: ``u = K @ [q, qd, xi]``, ``xi_dot = q - r`` (Eq 3.13),
  ``K = [-kp, -kd, -ki]`` (Eq 3.14);
- observer (Eq 5.19): ``xhat_dot = A xhat + B u [+ (0, gravity_accel2(y_q))] - L (y - C xhat)``,
  error dynamics ``A + L C``. ``gravity_input`` says whether the link-2 gravity acceleration is a
  known input evaluated at the observer's position input (then A is LTI and the error is exactly
  ``A + L C``).

Owns the gains data classes and the gains file format. Must not solve LMIs (that is
:mod:`gimbal_rt.synthesis.design`, imported lazily by :func:`default_gains` only).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.model.params import read_toml
from gimbal_rt.synthesis.spec import DesignSpec, SpecError, spec_from_dict, spec_to_dict

if TYPE_CHECKING:
    from gimbal_rt.model import GimbalParams

__all__ = [
    "GainsError", "Link2Region", "ControllerGains", "ObserverLink", "ObserverGains",
    "RegionReport", "Gains", "load_gains", "save_gains", "default_gains", "gains_from_dict",
    "gains_to_dict", "model_numbers", "FORMAT_VERSION",
]

FloatArray = NDArray[np.float64]
FORMAT_VERSION = 1
#: How close a gains file's control_model numbers must be to the model code's (relative).
MODEL_REL_TOL = 1e-7

# Observer model names recorded per link (ObserverLink.model).
OBSERVER_MODELS = {
    "lti": "A constant (link 3, Eq 3.12)",
    "theta1-mid": "A at theta1_mid (Eq 5.18), L robust over both theta1 vertices",
    "gravity-input": "A = [[0,1],[0,theta3]], link-2 gravity a known input at the position input",
    "lpv-theta2": "A(theta2) scheduled in real time (Eq 5.26), L robust over the whole polytope",
}


class GainsError(ValueError):
    """A gains file is malformed or was computed from other parameters; names the key."""


def _frozen(a: Any, shape: tuple[int, ...]) -> FloatArray:
    arr = np.array(a, dtype=np.float64).reshape(shape)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Link2Region:
    """One hybrid region of the link-2 controller (sign of q2): gains at its two theta2 vertices."""

    theta_min: float  # lower theta2 vertex of the region (Table 3.2)
    theta_max: float  # upper theta2 vertex
    k_min: FloatArray  # (3,) gain at theta_min (K underbar of Eq 3.24)
    k_max: FloatArray  # (3,) gain at theta_max (K overbar of Eq 3.24)

    def __post_init__(self) -> None:
        object.__setattr__(self, "k_min", _frozen(self.k_min, (3,)))
        object.__setattr__(self, "k_max", _frozen(self.k_max, (3,)))
        if not self.theta_max > self.theta_min:
            raise GainsError(f"link2 region: theta_max {self.theta_max} <= "
                             f"theta_min {self.theta_min}")


def _no_theta2(q2: float) -> float:
    raise GainsError("ControllerGains.theta2 not set: build it with the model's theta2 "
                     "(load_gains / default_gains do)")


@dataclass(frozen=True, eq=False)
class ControllerGains:
    """State-feedback gains of the three I-PD controllers (Eq 3.14), link 2 gain-scheduled."""

    k1: FloatArray  # (3,) robust over both theta1 vertices (Eq 3.15-3.17)
    neg: Link2Region  # q2 < 0 region (Table 3.2, q2 in [-pi, -q2_clamp])
    pos: Link2Region  # q2 >= 0 region (q2 in [q2_clamp, pi]; q2 == 0 uses it, App. B.2)
    q2_clamp: float  # |q2| is clamped to >= q2_clamp before theta2 is evaluated (App. B.2)
    k3: FloatArray  # (3,) LTI (Eq 3.25-3.27)
    # theta2(q2) of the model (Eq 3.10, already clamped); not part of the file.
    theta2: Callable[[float], float] = field(default=_no_theta2, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "k1", _frozen(self.k1, (3,)))
        object.__setattr__(self, "k3", _frozen(self.k3, (3,)))
        # Plain float tuples for the hot path (indexing numpy scalars is slower and allocates).
        object.__setattr__(self, "_neg", (self.neg.theta_min, self.neg.theta_max,
                                          *map(float, self.neg.k_min), *map(float, self.neg.k_max)))
        object.__setattr__(self, "_pos", (self.pos.theta_min, self.pos.theta_max,
                                          *map(float, self.pos.k_min), *map(float, self.pos.k_max)))

    def schedule(self, q2: float) -> tuple[int, float]:
        """Region (-1 for q2 < 0, +1 otherwise) and h in [0, 1] (Eq 3.23, App. B.2).

        |q2| is clamped to >= q2_clamp; h is clamped to [0, 1] so that a theta2 outside the
        designed polytope (|q2| > pi) uses the nearest vertex gain instead of extrapolating.
        """
        if q2 < 0.0:
            sign = -1
            qc = -self.q2_clamp if q2 > -self.q2_clamp else q2
            r = self._neg  # type: ignore[attr-defined]
        else:
            sign = 1
            qc = self.q2_clamp if q2 < self.q2_clamp else q2
            r = self._pos  # type: ignore[attr-defined]
        h = (self.theta2(qc) - r[0]) / (r[1] - r[0])
        if h < 0.0:
            h = 0.0
        elif h > 1.0:
            h = 1.0
        return sign, h

    def k2_floats(self, q2: float) -> tuple[float, float, float]:
        """K(q2) = K_min (1 - h) + K_max h of the region of q2 (Eq 3.24), as three floats."""
        sign, h = self.schedule(q2)
        r = self._neg if sign < 0 else self._pos  # type: ignore[attr-defined]
        g = 1.0 - h
        return (r[2] * g + r[5] * h, r[3] * g + r[6] * h, r[4] * g + r[7] * h)

    def k2_into(self, q2: float, out: FloatArray) -> FloatArray:
        """Write K(q2) into ``out`` (shape (3,)) without allocating; returns ``out``."""
        a, b, c = self.k2_floats(q2)
        out[0] = a
        out[1] = b
        out[2] = c
        return out

    def k2(self, q2: float) -> FloatArray:
        """K(q2) as a new (3,) array (Eq 3.23-3.24); use k2_into / k2_floats in the 1 kHz loop."""
        return np.array(self.k2_floats(q2))

    def k(self, link: int, q2: float = 0.0) -> FloatArray:
        """Gain of ``link`` (1..3); link 2 scheduled at ``q2``."""
        if link == 1:
            return self.k1
        if link == 2:
            return self.k2(q2)
        if link == 3:
            return self.k3
        raise ValueError(f"link must be 1, 2 or 3, got {link}")


@dataclass(frozen=True, eq=False)
class ObserverLink:
    """Luenberger observer of one link (Eq 5.19), for C = I and for C = [1 0]."""

    model: str  # one of OBSERVER_MODELS
    a: FloatArray  # (2, 2) observer A
    b: float  # input gain: B = [0, b]
    gravity_input: bool  # link-2 gravity acceleration added as a known input
    l_full: FloatArray  # (2, 2) gain for C = I
    l_position: FloatArray  # (2,) gain for C = [1 0]

    def __post_init__(self) -> None:
        if self.model not in OBSERVER_MODELS:
            raise GainsError(f"observer model {self.model!r}: expected one of "
                             f"{', '.join(OBSERVER_MODELS)}")
        object.__setattr__(self, "a", _frozen(self.a, (2, 2)))
        object.__setattr__(self, "l_full", _frozen(self.l_full, (2, 2)))
        object.__setattr__(self, "l_position", _frozen(self.l_position, (2,)))

    def error_matrix(self, position_only: bool) -> FloatArray:
        """A + L C of the estimation error (Eq 5.19 with e = x - xhat)."""
        if position_only:
            return self.a + np.outer(self.l_position, [1.0, 0.0])
        return self.a + self.l_full


@dataclass(frozen=True, eq=False)
class ObserverGains:
    """Observers of links 1-3 (used by default) and the thesis' link-2 polytope version."""

    link1: ObserverLink
    link2: ObserverLink
    link3: ObserverLink
    link2_polytope: ObserverLink | None = None  # comparison only (thesis Section 5.3)

    def link(self, i: int) -> ObserverLink:
        if i not in (1, 2, 3):
            raise ValueError(f"link must be 1, 2 or 3, got {i}")
        value: ObserverLink = getattr(self, f"link{i}")
        return value


@dataclass(frozen=True)
class RegionReport:
    """Achieved poles of one design at one vertex (or grid point), continuous and discrete."""

    # "controller" | "observer_full" | "observer_position" | "polytope_full" | "polytope_position"
    design: str
    link: int
    vertex: str  # e.g. "theta1_min", "neg.theta_max", "lti"
    theta: float  # value of the varying parameter there (nan for LTI)
    poles_re: tuple[float, ...]
    poles_im: tuple[float, ...]
    slowest: float  # min |Re s|, rad/s
    fastest: float  # max |Re s|, rad/s
    cone_deg: float  # max angle of a pole from the negative real axis
    discrete_radius: float  # spectral radius at the sample time (with delay for controllers)
    dominant_shift: float  # max relative shift of the dominant poles, discrete vs continuous

    @property
    def poles(self) -> tuple[complex, ...]:
        return tuple(complex(r, i) for r, i in zip(self.poles_re, self.poles_im, strict=True))


@dataclass(frozen=True, eq=False)
class Gains:
    """A gains file: the spec it was designed for, the gains, the achieved regions, the model."""

    spec: DesignSpec
    controller: ControllerGains
    observer: ObserverGains
    regions: tuple[RegionReport, ...]
    params_hash: str
    generator: str = ""
    # The control-model numbers the designs used (b_i, theta bounds, ...), see model_numbers().
    model: tuple[tuple[str, float], ...] = ()


def model_numbers(cm: Any) -> tuple[tuple[str, float], ...]:
    """The numbers of a ``ControlModel`` a design depends on, in a fixed order.

    Stored in the gains file next to ``params_hash``: a change of the control model's code
    (not only of the parameters) is detected on load as well.
    """
    return (("b1", float(cm.b[0])), ("b2", float(cm.b[1])), ("b3", float(cm.b[2])),
            ("theta1_min", float(cm.theta1_min)), ("theta1_max", float(cm.theta1_max)),
            ("theta2_neg_min", float(cm.theta2_neg[0])),
            ("theta2_neg_max", float(cm.theta2_neg[1])),
            ("theta2_pos_min", float(cm.theta2_pos[0])),
            ("theta2_pos_max", float(cm.theta2_pos[1])),
            ("theta3", float(cm.theta3)), ("theta_link3", float(cm.theta_link3)),
            ("q2_clamp", float(cm.q2_clamp)))


# --------------------------------------------------------------------------- file format

def _get(table: dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(table, dict):
        raise GainsError(f"{where}: expected a table")
    if key not in table:
        raise GainsError(f"{where + '.' if where else ''}{key}: missing")
    return table[key]


def _f(table: dict[str, Any], key: str, where: str) -> float:
    v = _get(table, key, where)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise GainsError(f"{where}.{key}: expected a finite number, got {v!r}")
    return float(v)


def _vec(table: dict[str, Any], key: str, where: str, shape: tuple[int, ...]) -> FloatArray:
    v = _get(table, key, where)
    try:
        arr = np.array(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GainsError(f"{where}.{key}: expected numbers of shape {shape}") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise GainsError(f"{where}.{key}: expected finite numbers of shape {shape}, got {v!r}")
    return arr


def _observer_from(t: Any, where: str) -> ObserverLink:
    model = _get(t, "model", where)
    if model not in OBSERVER_MODELS:
        raise GainsError(f"{where}.model: expected one of {', '.join(OBSERVER_MODELS)}, "
                         f"got {model!r}")
    grav = _get(t, "gravity_input", where)
    if not isinstance(grav, bool):
        raise GainsError(f"{where}.gravity_input: expected true or false")
    return ObserverLink(model, _vec(t, "a", where, (2, 2)), _f(t, "b", where), grav,
                        _vec(t, "l_full", where, (2, 2)), _vec(t, "l_position", where, (2,)))


def gains_from_dict(data: dict[str, Any], theta2: Callable[[float], float] = _no_theta2,
                    source: str = "gains") -> Gains:
    """Validate a parsed gains document into :class:`Gains`; :class:`GainsError` names the key."""
    fmt = _get(data, "format", "")
    if fmt != FORMAT_VERSION:
        raise GainsError(f"{source}: format: expected {FORMAT_VERSION}, got {fmt!r}")
    params_hash = _get(data, "params_hash", "")
    if not isinstance(params_hash, str) or not params_hash:
        raise GainsError(f"{source}: params_hash: expected a non-empty string")
    try:
        spec = spec_from_dict(_get(data, "spec", ""), "spec")
    except SpecError as exc:
        raise GainsError(f"{source}: spec: {exc}") from exc
    c = _get(data, "controller", "")
    l2 = _get(c, "link2", "controller")
    regions = []
    for name in ("neg", "pos"):
        t = _get(l2, name, "controller.link2")
        w = f"controller.link2.{name}"
        regions.append(Link2Region(_f(t, "theta_min", w), _f(t, "theta_max", w),
                                   _vec(t, "k_min", w, (3,)), _vec(t, "k_max", w, (3,))))
    ctrl = ControllerGains(_vec(c, "k1", "controller", (3,)), regions[0], regions[1],
                           _f(c, "q2_clamp", "controller"), _vec(c, "k3", "controller", (3,)),
                           theta2)
    o = _get(data, "observer", "")
    poly = o.get("link2_polytope") if isinstance(o, dict) else None
    links = [_observer_from(_get(o, f"link{i}", "observer"), f"observer.link{i}")
             for i in (1, 2, 3)]
    obs = ObserverGains(links[0], links[1], links[2],
                        None if poly is None else _observer_from(poly, "observer.link2_polytope"))
    reps = []
    for n, r in enumerate(data.get("region", [])):
        w = f"region[{n}]"
        try:
            reps.append(RegionReport(
                str(_get(r, "design", w)), int(_get(r, "link", w)), str(_get(r, "vertex", w)),
                float(_get(r, "theta", w)),
                tuple(float(x) for x in _get(r, "poles_re", w)),
                tuple(float(x) for x in _get(r, "poles_im", w)),
                _f(r, "slowest", w), _f(r, "fastest", w), _f(r, "cone_deg", w),
                _f(r, "discrete_radius", w), _f(r, "dominant_shift", w)))
        except (TypeError, ValueError) as exc:
            if isinstance(exc, GainsError):
                raise
            raise GainsError(f"{source}: {w}: malformed ({exc})") from exc
    mt = _get(data, "control_model", "")
    model = tuple((k, _f(mt, k, "control_model")) for k in _MODEL_KEYS)
    return Gains(spec, ctrl, obs, tuple(reps), params_hash, str(data.get("generator", "")),
                 model)


_MODEL_KEYS = ("b1", "b2", "b3", "theta1_min", "theta1_max", "theta2_neg_min", "theta2_neg_max",
               "theta2_pos_min", "theta2_pos_max", "theta3", "theta_link3", "q2_clamp")


def _observer_to(o: ObserverLink) -> dict[str, Any]:
    return {"model": o.model, "gravity_input": o.gravity_input, "b": float(o.b),
            "a": o.a.tolist(), "l_full": o.l_full.tolist(), "l_position": o.l_position.tolist()}


def gains_to_dict(g: Gains) -> dict[str, Any]:
    """Inverse of :func:`gains_from_dict`."""
    c = g.controller
    obs: dict[str, Any] = {f"link{i}": _observer_to(g.observer.link(i)) for i in (1, 2, 3)}
    if g.observer.link2_polytope is not None:
        obs["link2_polytope"] = _observer_to(g.observer.link2_polytope)
    return {
        "format": FORMAT_VERSION,
        "params_hash": g.params_hash,
        "generator": g.generator,
        "control_model": dict(g.model),
        "spec": spec_to_dict(g.spec),
        "controller": {
            "q2_clamp": c.q2_clamp, "k1": c.k1.tolist(), "k3": c.k3.tolist(),
            "link2": {name: {"theta_min": r.theta_min, "theta_max": r.theta_max,
                             "k_min": r.k_min.tolist(), "k_max": r.k_max.tolist()}
                      for name, r in (("neg", c.neg), ("pos", c.pos))},
        },
        "observer": obs,
        "region": [{"design": r.design, "link": r.link, "vertex": r.vertex,
                    "theta": float(r.theta),
                    "slowest": r.slowest, "fastest": r.fastest, "cone_deg": r.cone_deg,
                    "discrete_radius": r.discrete_radius, "dominant_shift": r.dominant_shift,
                    "poles_re": list(r.poles_re), "poles_im": list(r.poles_im)}
                   for r in g.regions],
    }


# Minimal TOML writer for the shapes above (tomllib only reads). Floats use repr: exact round trip.
def _tv(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_tv(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _emit(table: dict[str, Any], prefix: str, lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)
               and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    for k, v in scalars.items():
        lines.append(f"{k} = {_tv(v)}")
    for k, v in table.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{name}]")
            _emit(v, name, lines)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append("")
                lines.append(f"[[{name}]]")
                _emit(item, name, lines)


def save_gains(gains: Gains, path: str | Path) -> None:
    """Write ``gains`` as TOML (read back by :func:`load_gains` to the same numbers)."""
    lines = ["# Gains of the gimbal_rt LPV I-PD controllers and observers.",
             "# Generated by `gimbal-rt synth`; do not edit: re-run it (see docs/gains.md).", ""]
    _emit(gains_to_dict(gains), "", lines)
    Path(path).write_text("\n".join(lines) + "\n")


def _model_for(params: GimbalParams) -> Any:
    from gimbal_rt.model import control_model

    return control_model(params)


def load_gains(path: str | Path, params: GimbalParams) -> Gains:
    """Load a gains file for the controller's model ``params`` (no default: the caller decides
    the model, e.g. ``gimbal_rt.model.default_params()`` for the shipped one).

    Raises :class:`GainsError` naming the key if the file is malformed, and refuses a file whose
    ``params_hash`` is not the hash of ``params`` (gains computed for another model), or whose
    ``control_model`` numbers differ from what the model code computes now.
    """
    return _from_data(read_toml(path, GainsError), params, str(path))


def _from_data(data: dict[str, Any], params: GimbalParams, source: str) -> Gains:
    cm = _model_for(params)
    want = str(cm.params_hash)
    got = data.get("params_hash")
    if got != want:
        raise GainsError(
            f"{source}: params_hash {got!r} does not match the model parameters ({want!r}); "
            "these gains were computed for other parameters: run `gimbal-rt synth --params FILE "
            "--out FILE` for this model")
    g = gains_from_dict(data, cm.theta2, source)
    for (key, old), (_, new) in zip(g.model, model_numbers(cm), strict=True):
        # 1e-7: the bounds' local search stops within ~1e-9 of its optimum (L-BFGS-B's ftol
        # where the shipped files were computed), a change of the model's code moves them more
        if not math.isclose(old, new, rel_tol=MODEL_REL_TOL, abs_tol=1e-12):
            raise GainsError(
                f"{source}: control_model.{key} = {old!r} but the model now computes {new!r}; "
                "the control model changed since these gains were computed: re-run `gimbal-rt "
                "synth --out FILE`")
    return g


def default_gains(params: GimbalParams) -> Gains:
    """The shipped gains (gimbal_rt/data/gains.toml) if computed for the model ``params``, else
    a fresh synthesis for it with the default spec (a few seconds)."""
    cm = _model_for(params)
    want = str(cm.params_hash)
    try:
        text = resources.files("gimbal_rt.data").joinpath("gains.toml").read_text()
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError):
        data = None
    if data is not None and data.get("params_hash") == want:
        try:
            return _from_data(data, params, "gimbal_rt/data/gains.toml")
        except GainsError:
            pass  # stale shipped file (model code changed): design afresh below
    from gimbal_rt.synthesis.design import synthesize

    return synthesize(params)
