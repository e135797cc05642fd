"""``gimbal-rt identify`` on the busless model (the plant and sensors of the emulated drives,
without the bus: fast enough for four plants): the written parameter file against the true
plant. The excitation is 20 s of gimbal time instead of the default 120 s (the issue allows a
shorter one in tests); the figures measured there are well inside the limits asserted, which
are the issue's (docs/identify.md). The fixed plants' runs also check the shipped
identifications of those plants (tests/data/identified-*.toml) against a fresh one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.model import default_params
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model.params import GimbalParams, load_params

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "tests" / "data"
DURATION = "20"


def _identify(tmp_path: Path, plant: Path | None, capsys: pytest.CaptureFixture[str]
              ) -> tuple[GimbalParams, str]:
    out = tmp_path / "identified.toml"
    argv = ["identify", "--out", str(out), "--bus", "none", "--duration", DURATION]
    if plant is not None:
        argv += ["--plant", str(plant)]
    assert main(argv) == 0
    text, _ = capsys.readouterr()
    return load_params(out), text


def _errors(true: GimbalParams, ident: GimbalParams) -> tuple[float, float]:
    """(mass matrix: max entry error / max diagonal entry, gravity: max error / max |g|) over
    40 random poses."""
    rng = np.random.default_rng(40)
    worst_b = worst_g = 0.0
    for q in rng.uniform(-np.pi, np.pi, (40, 3)):
        bt = dyn.mass_matrix(q, true)
        worst_b = max(worst_b, float(np.max(np.abs(dyn.mass_matrix(q, ident) - bt))
                                     / np.max(np.diag(bt))))
        gt = dyn.gravity_torque(q, true)
        worst_g = max(worst_g, float(np.max(np.abs(dyn.gravity_torque(q, ident) - gt))
                                     / np.max(np.abs(gt))))
    return worst_b, worst_g


def _coulomb(p: GimbalParams) -> np.ndarray:
    return np.array(p.friction.coulomb if p.friction is not None else (0.0, 0.0, 0.0))


def test_nominal_plant_recovered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ident, table = _identify(tmp_path, None, capsys)
    true = default_params()
    eb, eg = _errors(true, ident)
    assert eb < 0.01 and eg < 0.01, (eb, eg)
    assert np.all(np.abs(np.array(ident.viscous_axes) - 1.0) < 0.02)
    assert np.all(np.abs(_coulomb(ident)) < 0.005)
    assert "held-out prediction rms, identified" in table
    assert "std err" in table


@pytest.mark.parametrize("name", ["heavy", "light", "sticky"])
def test_fixed_plants_recovered(name: str, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    path = PLANTS / f"plant-{name}.toml"
    true = load_params(path)
    ident, _ = _identify(tmp_path, path, capsys)
    eb, eg = _errors(true, ident)
    assert eb < 0.05 and eg < 0.05, (eb, eg)
    tv = np.array(true.viscous_axes)
    assert np.all(np.abs(np.array(ident.viscous_axes) - tv) < 0.10 * tv)
    tc = _coulomb(true)
    assert np.all(np.abs(_coulomb(ident) - tc) < 0.15 * tc + 0.005)
    assert ident.friction is not None and min(ident.friction.static) >= min(
        ident.friction.coulomb)
    # the shipped identification of this plant (tests/data/identified-<name>.toml, used by
    # tests/test_identify_table42.py) is still what identify finds, within the same limits
    shipped = load_params(PLANTS / f"identified-{name}.toml")
    sb, sg = _errors(shipped, ident)
    assert sb < 0.05 and sg < 0.05, (sb, sg)
    sv = np.array(shipped.viscous_axes)
    assert np.all(np.abs(np.array(ident.viscous_axes) - sv) < 0.10 * sv)
    sc = _coulomb(shipped)
    assert np.all(np.abs(_coulomb(ident) - sc) < 0.15 * sc + 0.005)
    print(f"\nplant-{name}: identified against the true plant: mass matrix {eb:.4f}, gravity "
          f"{eg:.4f}; against the shipped identified-{name}.toml: {sb:.2e}, {sg:.2e}")
