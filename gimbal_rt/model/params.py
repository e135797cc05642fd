"""Physical parameters of the gimbal: loading, validation and identity.

Owns the parameter data file format (``gimbal_rt/data/gimbal_params.toml``, and the plant
files of the same format whose ``[friction]`` also has per-axis Coulomb, static and Stribeck
terms), the frozen :class:`GimbalParams` / :class:`FrictionParams` it loads into, and
:func:`params_to_toml`, which writes one back exactly. Must not compute any dynamics: the rest
of ``gimbal_rt.model`` takes these numbers as inputs.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["LinkParams", "FrictionParams", "GimbalParams", "ParamsError", "load_params",
           "default_params", "read_toml", "params_to_toml", "with_friction",
           "STRIBECK_VELOCITY"]

#: Default Stribeck velocity (rad/s) of a plant file that gives none.
STRIBECK_VELOCITY = 0.01

Triple = tuple[float, float, float]


class ParamsError(ValueError):
    """A parameter file is malformed; the message names the offending key."""


@dataclass(frozen=True)
class LinkParams:
    """One link: mass (kg), centre of mass in its own DH frame (m), inertia about the CoM (kg m^2).

    The inertia tensor is ``[[ixx, 0, -ixz], [0, iyy, 0], [-ixz, 0, izz]]`` (thesis Appendix A).
    """

    mass: float
    com: tuple[float, float, float]
    ixx: float
    iyy: float
    izz: float
    ixz: float

    def inertia(self) -> tuple[tuple[float, float, float], ...]:
        return ((self.ixx, 0.0, -self.ixz), (0.0, self.iyy, 0.0), (-self.ixz, 0.0, self.izz))


@dataclass(frozen=True)
class FrictionParams:
    """Per-axis joint friction of a plant: Stribeck curve plus viscous, for qd != 0

    ``tau_f = viscous*qd + (coulomb + (static - coulomb) * exp(-(qd/stribeck_velocity)^2))
    * sign(qd)``; at rest a joint sticks while the torque needed to hold it is at most
    ``static`` (the breakaway torque). Units: N m s/rad, N m, N m, rad/s.
    """

    viscous: Triple
    coulomb: Triple
    static: Triple
    stribeck_velocity: Triple

    def __post_init__(self) -> None:
        for name in ("viscous", "coulomb", "static", "stribeck_velocity"):
            v = tuple(float(x) for x in getattr(self, name))
            object.__setattr__(self, name, v)  # plain floats: the plant's arithmetic is on them
            if len(v) != 3 or not all(math.isfinite(x) and x >= 0.0 for x in v):
                raise ValueError(f"friction.{name}: expected 3 finite numbers >= 0, got {v!r}")
        for i in range(3):
            if self.static[i] < self.coulomb[i]:
                raise ValueError(f"friction.static[{i}]: {self.static[i]} is below "
                                 f"friction.coulomb[{i}] ({self.coulomb[i]})")
            if not self.stribeck_velocity[i] > 0.0:
                raise ValueError(f"friction.stribeck_velocity[{i}]: must be > 0")

    @property
    def sticky(self) -> tuple[bool, bool, bool]:
        """Per axis: has a breakaway torque, so it can stick (static > 0)."""
        s = self.static
        return (s[0] > 0.0, s[1] > 0.0, s[2] > 0.0)


@dataclass(frozen=True)
class GimbalParams:
    """All the physical parameters of the 3-axis gimbal (thesis Tables 2.2-2.5), SI units.

    ``friction`` None is the thesis' model, the one the controller is designed on: viscous
    friction ``F_v = viscous I`` only, on the smooth path of the generated dynamics. A plant
    with Coulomb/static friction or per-axis viscous friction carries :class:`FrictionParams`;
    its ``viscous`` is then the mean of the three (what a scalar consumer, e.g. the control
    model, takes) and the plant applies ``friction`` instead.
    """

    link1: LinkParams
    link2: LinkParams
    link3: LinkParams
    viscous: float  # f_v, N m s / rad (Table 2.5, F_v = f_v I)
    gravity: float  # m / s^2 along +z0 (Eq 2.18)
    friction: FrictionParams | None = None

    def __post_init__(self) -> None:
        f = self.friction
        # One truth for the viscous term: a replace() of viscous alone must not be ignored.
        if f is not None and self.viscous != _mean(f.viscous):
            raise ValueError(f"viscous ({self.viscous}) must be the mean of friction.viscous "
                             f"{f.viscous} when friction is given")

    @property
    def viscous_axes(self) -> Triple:
        """The viscous coefficient of each axis (N m s / rad)."""
        if self.friction is not None:
            return self.friction.viscous
        v = self.viscous
        return (v, v, v)

    @property
    def links(self) -> tuple[LinkParams, LinkParams, LinkParams]:
        return (self.link1, self.link2, self.link3)

    def as_vector(self) -> tuple[float, ...]:
        """The flat parameter vector the generated dynamics code takes (order of ``SYMBOLS``)."""
        out: list[float] = []
        for link in self.links:
            out += [link.mass, link.com[0], link.com[1], link.com[2],
                    link.ixx, link.iyy, link.izz, link.ixz]
        out += [self.viscous, self.gravity]
        return tuple(out)

    @property
    def hash(self) -> str:
        """SHA-256 of the parameter values (repr of floats is exact), identifying a model."""
        text = ",".join(repr(float(v)) for v in self.as_vector())
        f = self.friction
        if f is not None:  # a frictionless parameter set keeps the hash it always had
            text += ";friction:" + ",".join(
                repr(float(x)) for x in (*f.viscous, *f.coulomb, *f.static,
                                         *f.stribeck_velocity))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _mean(v: Triple) -> float:
    return (v[0] + v[1] + v[2]) / 3.0


_LINK_KEYS = {f.name for f in fields(LinkParams)}
_FRICTION_KEYS = {"viscous", "coulomb", "static", "stribeck_velocity"}


def _number(table: dict[str, Any], key: str, where: str, *, positive: bool = False) -> float:
    if key not in table:
        raise ParamsError(f"{where}.{key}: missing")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParamsError(f"{where}.{key}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ParamsError(f"{where}.{key}: must be finite, got {value}")
    if positive and value <= 0.0:
        raise ParamsError(f"{where}.{key}: must be > 0, got {value}")
    return value


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ParamsError(f"{where}: unknown key(s) {', '.join(unknown)}")


def _link(table: Any, where: str) -> LinkParams:
    if not isinstance(table, dict):
        raise ParamsError(f"{where}: expected a table")
    _check_keys(table, _LINK_KEYS, where)
    com = table.get("com")
    if com is None:
        raise ParamsError(f"{where}.com: missing")
    if not isinstance(com, list) or len(com) != 3:
        raise ParamsError(f"{where}.com: expected a list of 3 numbers")
    com_t = tuple(_number({"com": c}, "com", where) for c in com)
    link = LinkParams(
        mass=_number(table, "mass", where, positive=True),
        com=(com_t[0], com_t[1], com_t[2]),
        ixx=_number(table, "ixx", where, positive=True),
        iyy=_number(table, "iyy", where, positive=True),
        izz=_number(table, "izz", where, positive=True),
        ixz=_number(table, "ixz", where),
    )
    # A physical inertia tensor is positive definite and obeys the triangle inequalities.
    if link.ixx * link.izz - link.ixz**2 <= 0.0:
        raise ParamsError(f"{where}: inertia tensor not positive definite (ixx*izz <= ixz^2)")
    diag = (link.ixx, link.iyy, link.izz)
    for i in range(3):
        if diag[i] > diag[(i + 1) % 3] + diag[(i + 2) % 3] + 1e-12:
            raise ParamsError(f"{where}: inertia violates the triangle inequality")
    return link


def _axes(table: dict[str, Any], key: str, scalar_ok: bool, default: Triple | None) -> Triple:
    """``friction.KEY``: three numbers >= 0 (or one, if ``scalar_ok``), else ``default``."""
    where = f"friction.{key}"
    if key not in table:
        if default is None:
            raise ParamsError(f"{where}: missing")
        return default
    raw = table[key]
    if isinstance(raw, list):
        if len(raw) != 3:
            what = "one number or a list of 3" if scalar_ok else "a list of 3 numbers"
            raise ParamsError(f"{where}: expected {what}, got {len(raw)} values")
        vals = [_number({f"{key}[{i}]": x}, f"{key}[{i}]", "friction")
                for i, x in enumerate(raw)]
    elif scalar_ok:
        vals = [_number(table, key, "friction")] * 3
    else:
        raise ParamsError(f"{where}: expected a list of 3 numbers (one per axis), "
                          f"got {type(raw).__name__}")
    for i, x in enumerate(vals):
        if x < 0.0:
            raise ParamsError(f"{where}[{i}]: must be >= 0, got {x}")
    return (vals[0], vals[1], vals[2])


def _friction(table: dict[str, Any]) -> tuple[float, FrictionParams | None]:
    """(viscous scalar, per-axis friction or None for the thesis' viscous-only model)."""
    _check_keys(table, _FRICTION_KEYS, "friction")
    viscous = _axes(table, "viscous", True, None)
    coulomb = _axes(table, "coulomb", False, (0.0, 0.0, 0.0))
    static = _axes(table, "static", False, coulomb)
    vs = _axes(table, "stribeck_velocity", True, (STRIBECK_VELOCITY,) * 3)
    for i in range(3):
        if static[i] < coulomb[i]:
            raise ParamsError(f"friction.static[{i}]: {static[i]} N m is below "
                              f"friction.coulomb[{i}] ({coulomb[i]} N m); the breakaway "
                              "torque is at least the Coulomb friction")
        if vs[i] <= 0.0:
            raise ParamsError(f"friction.stribeck_velocity[{i}]: must be > 0, got {vs[i]}")
    return _normal(FrictionParams(viscous, coulomb, static, vs))


def _normal(f: FrictionParams) -> tuple[float, FrictionParams | None]:
    v = f.viscous
    if v[0] == v[1] == v[2] and max(f.static) == 0.0:
        # Viscous-only with one coefficient is exactly the thesis' model (same path, same hash).
        return v[0], None
    return _mean(v), f


def with_friction(p: GimbalParams, friction: FrictionParams) -> GimbalParams:
    """``p`` with ``friction`` (viscous-only with one coefficient: the thesis' form, no
    ``friction``, as a file saying so loads), so equal physics has one identity hash."""
    viscous, f = _normal(friction)
    return replace(p, viscous=viscous, friction=f)


def params_from_dict(data: dict[str, Any], source: str = "params") -> GimbalParams:
    """Validate a parsed parameter document (see gimbal_params.toml) into :class:`GimbalParams`.

    Errors read ``SOURCE: key: what`` (``p.toml: link2.mass: must be > 0, got -1.0``)."""
    try:
        return _params(data)
    except ParamsError as exc:
        raise ParamsError(f"{source}: {exc}") from None


def _params(data: dict[str, Any]) -> GimbalParams:
    unknown = sorted(set(data) - {"link1", "link2", "link3", "friction", "environment"})
    if unknown:
        raise ParamsError(f"unknown key(s) {', '.join(unknown)}")
    for key in ("link1", "link2", "link3", "friction", "environment"):
        if key not in data:
            raise ParamsError(f"{key}: missing (a [{key}] table is required)")
    friction, env = data["friction"], data["environment"]
    for key, table in (("friction", friction), ("environment", env)):
        if not isinstance(table, dict):
            raise ParamsError(f"{key}: expected a table, got {type(table).__name__}")
    _check_keys(env, {"gravity"}, "environment")
    links = (_link(data["link1"], "link1"), _link(data["link2"], "link2"),
             _link(data["link3"], "link3"))
    viscous, fric = _friction(friction)
    return GimbalParams(link1=links[0], link2=links[1], link3=links[2], viscous=viscous,
                        gravity=_number(env, "gravity", "environment"), friction=fric)


def params_to_toml(p: GimbalParams, comment: str = "") -> str:
    """``p`` as a parameter file :func:`load_params` reads back equal (floats as exact repr);
    ``comment``: lines put first, each prefixed with ``#``."""
    lines = [f"# {c}".rstrip() for c in comment.splitlines()]
    for i, link in enumerate(p.links, start=1):
        com = ", ".join(repr(float(c)) for c in link.com)
        lines += ["", f"[link{i}]", f"mass = {link.mass!r}", f"com = [{com}]",
                  f"ixx = {link.ixx!r}", f"iyy = {link.iyy!r}", f"izz = {link.izz!r}",
                  f"ixz = {link.ixz!r}"]
    lines += ["", "[friction]"]
    f = p.friction

    def three(v: Triple) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    if f is None:
        lines.append(f"viscous = {p.viscous!r}")
    else:
        lines += [f"viscous = {three(f.viscous)}", f"coulomb = {three(f.coulomb)}",
                  f"static = {three(f.static)}",
                  f"stribeck_velocity = {three(f.stribeck_velocity)}"]
    lines += ["", "[environment]", f"gravity = {p.gravity!r}", ""]
    return "\n".join(lines)


#: The largest TOML file any loader reads (the shipped ones are a few KiB; a gains file with
#: its verification tables ~20 KiB): a bigger one is refused before it is parsed.
MAX_TOML_BYTES = 1 << 20


def read_toml(path: str | Path, error: type[ValueError]) -> dict[str, Any]:
    """The parsed TOML document at ``path``; ``error`` (naming the file) if unreadable, larger
    than :data:`MAX_TOML_BYTES` or bad.

    Shared by every loader of the project's TOML files (parameters, design specs, gains,
    scenarios, the service config), so they all fail the same clear way.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_TOML_BYTES + 1)  # bounded even for a FIFO or /dev/zero
        if len(raw) > MAX_TOML_BYTES:
            raise error(f"{path}: larger than {MAX_TOML_BYTES} bytes, not a settings file")
        return tomllib.loads(raw.decode("utf-8"))
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file") from None


def load_params(path: str | Path) -> GimbalParams:
    """Load and validate a parameter file; raises :class:`ParamsError` naming the bad key."""
    return params_from_dict(read_toml(path, ParamsError), str(path))


@lru_cache(maxsize=1)
def default_params() -> GimbalParams:
    """The shipped parameters (thesis Tables 2.2-2.5, m1 from Appendix A)."""
    text = resources.files("gimbal_rt.data").joinpath("gimbal_params.toml").read_text()
    return params_from_dict(tomllib.loads(text), "gimbal_params.toml")
