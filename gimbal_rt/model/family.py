"""The plant family: seeded plants around the shipped parameters, and ``gimbal-rt plants``.

Owns :class:`PlantFamily` (the family's definition, docs/model.md "The plant family"),
:meth:`PlantFamily.draw` (plant ``index`` of ``seed``: its own random stream, so it does not
depend on how many are drawn), :meth:`PlantFamily.corners` and the ``plants`` sub-command,
which writes them as parameter files (gimbal_rt.model.params.params_to_toml, loadable by
``load_params``). Must not compute dynamics nor run anything but the drawing.

Physical consistency: a drawn inertia tensor must be positive definite and its principal
moments must obey the triangle inequalities (which implies the loader's check on the diagonal
entries). A link whose four drawn inertia factors break that is **redrawn** (its inertia
factors only, from the same stream, up to :data:`MAX_REDRAWS` times): the family's inertias are
the stated uniform draws conditioned on being physical. Scaling a tensor back into shape would
move mass to the bounds' edges instead.
"""

from __future__ import annotations

import argparse
import math
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from gimbal_rt.model.params import (
    FrictionParams,
    GimbalParams,
    LinkParams,
    default_params,
    params_to_toml,
    with_friction,
)

__all__ = ["PlantFamily", "FAMILY", "MAX_REDRAWS", "physical_inertia", "register", "run",
           "MAX_PLANTS"]

#: Redraws of one link's inertia factors before the family gives up (never reached: a link of
#: the shipped set is accepted about half the time or more).
MAX_REDRAWS = 1000
#: Most plants one ``gimbal-rt plants`` writes.
MAX_PLANTS = 10000

Range = tuple[float, float]


def physical_inertia(link: LinkParams) -> bool:
    """Positive definite, and the principal moments obey the triangle inequalities."""
    m = np.array(link.inertia())
    w = np.linalg.eigvalsh(m)
    if w[0] <= 0.0:
        return False
    return bool(w[2] <= w[0] + w[1])


@dataclass(frozen=True)
class PlantFamily:
    """What a plant of the family may be, relative to the nominal (shipped) parameters.

    Uniform factors per link: ``mass``, each inertia-tensor component (``ixx``, ``iyy``,
    ``izz``, ``ixz``, each its own factor) ``inertia``, each centre-of-mass coordinate ``com``
    (a zero coordinate stays zero: link 3's centre of mass stays on its axis). Per axis:
    viscous friction ``viscous`` x the nominal, log-uniform; Coulomb friction ``coulomb`` N m,
    uniform; static (breakaway) = Coulomb x ``static_ratio``, uniform; Stribeck velocity
    ``stribeck_velocity`` rad/s, log-uniform. Gravity is the nominal's.
    """

    mass: Range = (0.75, 1.25)
    inertia: Range = (0.75, 1.25)
    com: Range = (0.9, 1.1)
    viscous: Range = (0.3, 3.0)
    coulomb: Range = (0.0, 0.15)
    static_ratio: Range = (1.0, 1.5)
    stribeck_velocity: Range = (0.005, 0.05)

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "com", "viscous", "coulomb", "static_ratio",
                     "stribeck_velocity"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
                raise ValueError(f"family.{name}: expected 0 <= lo <= hi, got {(lo, hi)}")
        for name in ("mass", "inertia", "com", "viscous", "stribeck_velocity"):
            if getattr(self, name)[0] <= 0.0:
                raise ValueError(f"family.{name}: the low end must be > 0")
        if self.static_ratio[0] < 1.0:
            raise ValueError("family.static_ratio: static is at least the Coulomb friction")

    # ------------------------------------------------------------------ building plants
    @staticmethod
    def make(nominal: GimbalParams, mass: tuple[float, float, float],
             inertia: tuple[tuple[float, float, float, float], ...],
             com: tuple[tuple[float, float, float], ...], viscous: tuple[float, float, float],
             coulomb: tuple[float, float, float], static: tuple[float, float, float],
             stribeck_velocity: tuple[float, float, float]) -> GimbalParams:
        """The plant with these factors on ``nominal`` (viscous: factors of its per-axis
        coefficients) and these absolute Coulomb, static and Stribeck values."""
        links = []
        for i, link in enumerate(nominal.links):
            fi, fc = inertia[i], com[i]
            links.append(LinkParams(
                mass=link.mass * mass[i],
                com=(link.com[0] * fc[0], link.com[1] * fc[1], link.com[2] * fc[2]),
                ixx=link.ixx * fi[0], iyy=link.iyy * fi[1], izz=link.izz * fi[2],
                ixz=link.ixz * fi[3]))
        nv = nominal.viscous_axes
        visc = (nv[0] * viscous[0], nv[1] * viscous[1], nv[2] * viscous[2])
        fric = FrictionParams(visc, coulomb, static, stribeck_velocity)
        rigid = replace(nominal, link1=links[0], link2=links[1], link3=links[2],
                        viscous=nominal.viscous, friction=nominal.friction)
        return with_friction(rigid, fric)

    def draw(self, seed: int, index: int, nominal: GimbalParams | None = None) -> GimbalParams:
        """Plant ``index`` of ``seed``: its own stream (numpy PCG64 seeded by (seed, index))."""
        nom = nominal if nominal is not None else default_params()
        rng = np.random.default_rng([int(seed), int(index)])

        def u(r: Range) -> float:
            return float(rng.uniform(r[0], r[1]))

        def logu(r: Range) -> float:
            return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))

        mass, inertia, com = [], [], []
        for link in nom.links:
            mass.append(u(self.mass))
            com.append((u(self.com), u(self.com), u(self.com)))
            for _ in range(MAX_REDRAWS):
                fi = (u(self.inertia), u(self.inertia), u(self.inertia), u(self.inertia))
                trial = LinkParams(link.mass, link.com, link.ixx * fi[0], link.iyy * fi[1],
                                   link.izz * fi[2], link.ixz * fi[3])
                if physical_inertia(trial):
                    break
            else:
                raise ValueError(f"family: no physical inertia for a link in {MAX_REDRAWS} "
                                 "draws: the inertia range is too wide for the nominal")
            inertia.append(fi)
        viscous = (logu(self.viscous), logu(self.viscous), logu(self.viscous))
        coulomb = (u(self.coulomb), u(self.coulomb), u(self.coulomb))
        ratio = (u(self.static_ratio), u(self.static_ratio), u(self.static_ratio))
        static = (coulomb[0] * ratio[0], coulomb[1] * ratio[1], coulomb[2] * ratio[2])
        vs = (logu(self.stribeck_velocity), logu(self.stribeck_velocity),
              logu(self.stribeck_velocity))
        return self.make(nom, (mass[0], mass[1], mass[2]), tuple(inertia), tuple(com),
                         viscous, coulomb, static, vs)

    def corner(self, heavy: bool, sticky: bool,
               nominal: GimbalParams | None = None) -> GimbalParams:
        """A corner: every mass and inertia component at the family's low or high end (one
        factor for all, which keeps each tensor physical), centres of mass nominal; friction
        low (viscous x the low end, no Coulomb or static friction) or high (viscous x the high
        end, Coulomb at its high end, static at the high ratio, the widest Stribeck velocity)."""
        nom = nominal if nominal is not None else default_params()
        f = self.mass[1] if heavy else self.mass[0]
        g = self.inertia[1] if heavy else self.inertia[0]
        if sticky:
            v, c = self.viscous[1], self.coulomb[1]
            s, vs = c * self.static_ratio[1], self.stribeck_velocity[1]
        else:
            v, c, s, vs = self.viscous[0], self.coulomb[0], self.coulomb[0], \
                self.stribeck_velocity[1]
        return self.make(nom, (f, f, f), ((g, g, g, g),) * 3, ((1.0, 1.0, 1.0),) * 3,
                         (v, v, v), (c, c, c), (s, s, s), (vs, vs, vs))

    def corners(self, nominal: GimbalParams | None = None) -> dict[str, GimbalParams]:
        """The four corners by name: {light, heavy} x {smooth, sticky}."""
        return {f"{'heavy' if h else 'light'}-{'sticky' if s else 'smooth'}":
                self.corner(h, s, nominal) for h in (False, True) for s in (False, True)}

    def describe(self) -> str:
        return (f"mass x U{list(self.mass)}, inertia components x U{list(self.inertia)}, "
                f"com x U{list(self.com)}, viscous x logU{list(self.viscous)}, "
                f"coulomb U{list(self.coulomb)} N m, static = coulomb x "
                f"U{list(self.static_ratio)}, stribeck_velocity logU"
                f"{list(self.stribeck_velocity)} rad/s")


#: The family of issue 21 (docs/model.md "The plant family").
FAMILY = PlantFamily()


# ---------------------------------------------------------------------------- command line


def run(args: argparse.Namespace) -> int:
    n, seed = args.n, args.seed
    if not 0 <= n <= MAX_PLANTS:
        raise ValueError(f"--n: must be in [0, {MAX_PLANTS}], got {n}")
    if n == 0 and not args.corners:
        raise ValueError("--n: 0 plants and no --corners: nothing to write")
    if seed < 0:
        raise ValueError(f"--seed: must be >= 0, got {seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    out.mkdir(parents=True, exist_ok=True)  # OSError (unwritable): one line from gimbal-rt
    nominal = default_params()
    head = textwrap.fill(f"A plant of the family (gimbal-rt plants, gimbal_rt.model.family): "
                         f"{FAMILY.describe()}; nominal {nominal.hash}.", 96)
    written = []
    for i in range(n):
        p = FAMILY.draw(seed, i, nominal)
        path = out / f"plant-{i:03d}.toml"
        path.write_text(params_to_toml(p, f"{head}\nseed {seed}, index {i}; plant {p.hash}"))
        written.append(path)
    if args.corners:
        for name, p in FAMILY.corners(nominal).items():
            path = out / f"corner-{name}.toml"
            path.write_text(params_to_toml(p, f"{head}\ncorner {name}; plant {p.hash}"))
            written.append(path)
    print(f"gimbal-rt plants: {len(written)} plant file(s) in {out}"
          + (f" (seed {seed})" if n else ""))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("plants", help="draw seeded plant files from the plant family",
                       description="Write N seeded plant parameter files (the format of "
                                   "gimbal_rt/data/gimbal_params.toml, with friction) drawn "
                                   f"from the family: {FAMILY.describe()}.")
    p.add_argument("--n", type=int, default=50, help="how many plants (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--corners", action="store_true",
                   help="also the four corners: every mass and inertia low or high x friction "
                        "low or high")
    p.set_defaults(func=run)
