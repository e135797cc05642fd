"""Physical parameters of the gimbal: loading, validation and identity.

Owns the parameter data file format (``gimbal_rt/data/gimbal_params.toml``) and the frozen
:class:`GimbalParams` it loads into. Must not compute any dynamics: the rest of
``gimbal_rt.model`` takes these numbers as inputs.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, fields
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["LinkParams", "GimbalParams", "ParamsError", "load_params", "default_params",
           "read_toml"]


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
class GimbalParams:
    """All the physical parameters of the 3-axis gimbal (thesis Tables 2.2-2.5), SI units."""

    link1: LinkParams
    link2: LinkParams
    link3: LinkParams
    viscous: float  # f_v, N m s / rad (Table 2.5, F_v = f_v I)
    gravity: float  # m / s^2 along +z0 (Eq 2.18)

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
        return hashlib.sha256(text.encode()).hexdigest()[:16]


_LINK_KEYS = {f.name for f in fields(LinkParams)}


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
    _check_keys(friction, {"viscous"}, "friction")
    _check_keys(env, {"gravity"}, "environment")
    return GimbalParams(
        link1=_link(data["link1"], "link1"),
        link2=_link(data["link2"], "link2"),
        link3=_link(data["link3"], "link3"),
        viscous=_number(friction, "viscous", "friction", positive=True),
        gravity=_number(env, "gravity", "environment"),
    )


def read_toml(path: str | Path, error: type[ValueError]) -> dict[str, Any]:
    """The parsed TOML document at ``path``; ``error`` (naming the file) if unreadable or bad.

    Shared by every loader of the project's TOML files (parameters, design specs, gains,
    scenarios), so they all fail the same clear way.
    """
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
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
