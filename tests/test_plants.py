"""Plant files: refused when bad (naming file and key), chosen apart from the controller's
model (``--plant``, ``[plant] file``), the same on the emulated drives as busless, recorded by
hash; and ``gimbal-rt plants``, seeded, inside the family's stated bounds."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.model import ParamsError, default_params, load_params
from gimbal_rt.sim.runner import run_scenario
from gimbal_rt.sim.scenario import ScenarioError, load_scenario, scenario_from_dict, with_plant

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
STICKY = DATA / "plant-sticky.toml"
SHIPPED = resources.files("gimbal_rt.data").joinpath("gimbal_params.toml").read_text()
FRICTION = ("viscous = [0.5, 1.0, 2.0]\ncoulomb = [0.1, 0.05, 0.02]\n"
            "static = [0.12, 0.05, 0.03]\nstribeck_velocity = 0.01")
PLANT = SHIPPED.replace("viscous = 1.0", FRICTION)
STEP = {"duration": 1.0, "seed": 2, "controller": {"mode": "lpv"},
        "setpoint": [{"at": 0.0, "q": [0.5, -0.4, 0.3]}]}


def _one_line(err: str, *culprits: str) -> None:
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for c in culprits:
        assert c in lines[0], (c, lines[0])


def test_a_plant_file_loads_with_its_friction(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text(PLANT)
    p = load_params(f)
    assert p.friction is not None
    assert p.friction.viscous == (0.5, 1.0, 2.0) and p.friction.static == (0.12, 0.05, 0.03)
    assert p.friction.stribeck_velocity == (0.01, 0.01, 0.01)
    assert p.viscous == pytest.approx(3.5 / 3.0) and p.hash != default_params().hash
    f.write_text(SHIPPED.replace("viscous = 1.0", "viscous = 1.0\ncoulomb = [0.1, 0.1, 0.1]"))
    assert load_params(f).friction.static == (0.1, 0.1, 0.1)  # type: ignore[union-attr]


@pytest.mark.parametrize(("edit", "key"), [
    (("static = [0.12, 0.05, 0.03]", "static = [0.12, 0.04, 0.03]"), "friction.static[1]"),
    (("coulomb = [0.1, 0.05, 0.02]", "coulomb = [0.1, -0.05, 0.02]"), "friction.coulomb[1]"),
    (("viscous = [0.5, 1.0, 2.0]", "viscous = [0.5, -1.0, 2.0]"), "friction.viscous[1]"),
    (("viscous = [0.5, 1.0, 2.0]", "viscous = [0.5, 1.0]"), "friction.viscous"),
    (("coulomb = [0.1, 0.05, 0.02]", "coulomb = 0.1"), "friction.coulomb"),
    (("stribeck_velocity = 0.01", "stribeck_velocity = 0.0"), "friction.stribeck_velocity"),
    (("stribeck_velocity = 0.01", "stribeck = 0.01"), "friction: unknown key(s) stribeck"),
    ((PLANT[PLANT.index("[link2]"):PLANT.index("[link3]")], ""), "link2: missing"),
])
def test_bad_plant_files_are_refused_naming_file_and_key(tmp_path: Path,
                                                        edit: tuple[str, str], key: str) -> None:
    f = tmp_path / "bad-plant.toml"
    assert edit[0] in PLANT
    f.write_text(PLANT.replace(*edit))
    with pytest.raises(ParamsError) as err:
        load_params(f)
    assert str(err.value).startswith(f"{f}: ") and key in str(err.value), str(err.value)


def test_bad_plant_from_the_command_lines_is_one_line_before_anything_runs(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad-plant.toml"
    bad.write_text(PLANT.replace("static = [0.12, 0.05, 0.03]", "static = [0.0, 0.05, 0.03]"))
    sc = tmp_path / "s.toml"
    sc.write_text("duration = 0.01\n")
    assert main(["sim", str(sc), "--bus", "none", "--plant", str(bad)]) == 2
    _one_line(capsys.readouterr().err, "gimbal-rt sim: error:", str(bad), "friction.static[0]")
    assert main(["sim", str(sc), "--bus", "external", "-i", "virtual", "--plant",
                 str(STICKY)]) == 2
    _one_line(capsys.readouterr().err, "--plant", "--bus external")
    # [plant] in a scenario: the scenario's key, then the plant file's
    sc.write_text('duration = 0.01\n[plant]\nfile = "bad-plant.toml"\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(sc)
    assert all(w in str(err.value) for w in (str(sc), "plant.file", str(bad), "static[0]"))
    r = subprocess.run([sys.executable, "-m", "drive_emulator.cli", "-i", "virtual",
                        "--plant", str(bad), "--duration", "0.1"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2
    _one_line(r.stderr, "drive-emulator: error:", str(bad), "friction.static[0]")


def test_the_drive_emulator_process_runs_the_plant_it_is_given() -> None:
    r = subprocess.run([sys.executable, "-m", "drive_emulator.cli", "-i", "virtual", "-c",
                        "plant-test", "--plant", str(STICKY), "--duration", "0.2"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert f"plant {load_params(STICKY).hash}" in r.stdout


def test_scenario_plant_is_relative_to_the_scenario(tmp_path: Path) -> None:
    (tmp_path / "plants").mkdir()
    (tmp_path / "plants" / "p.toml").write_text(PLANT)
    sc = tmp_path / "s.toml"
    sc.write_text('duration = 0.01\n[plant]\nfile = "plants/p.toml"\n')
    s = load_scenario(sc)
    assert s.plant == load_params(tmp_path / "plants" / "p.toml")
    from drive_emulator.cli import emulator_config

    assert emulator_config(s).params == s.plant  # drive-emulator --scenario takes it too
    sc.write_text('duration = 0.01\n[plant]\nfiles = "p.toml"\n')
    with pytest.raises(ScenarioError, match="plant.files"):
        load_scenario(sc)


def test_embedded_drives_and_busless_model_run_the_same_plant() -> None:
    """The same plant file on the emulated drives (over the bus) and busless: the same
    trajectory up to what the bus adds (per-mille torque quantum, 8.3 mN m; the shipped
    plant's comparison in test_sim_embedded.py asks < 1e-3 rad, measured here 5e-4), while
    the plant itself moves the trajectory far more than that (the controller's model is the
    shipped one in all three runs)."""
    sc = with_plant(scenario_from_dict(STEP), STICKY)
    none, bus = run_scenario(sc, bus="none"), run_scenario(sc, bus="embedded")
    shipped = run_scenario(scenario_from_dict(STEP), bus="none")
    assert none.record is not None and bus.record is not None and shipped.record is not None
    diff = np.abs(none.record.q - bus.record.q).max()
    assert diff < 1e-3
    assert np.abs(none.record.q - shipped.record.q).max() > 10 * 1e-3
    h = load_params(STICKY).hash
    for res in (none, bus):
        assert res.summary["plant_hash"] == h
        assert res.summary["model_hash"] == default_params().hash
    assert shipped.summary["plant_hash"] == default_params().hash


def test_sim_plant_option_reaches_summary_and_log(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "s.toml"
    sc.write_text("duration = 0.05\n[controller]\nmode = \"lpv\"\n")
    out, summ = tmp_path / "run.mcap", tmp_path / "summary.json"
    assert main(["sim", str(sc), "--bus", "none", "--plant", str(STICKY), "--out", str(out),
                 "--summary", str(summ)]) == 0
    capsys.readouterr()
    s = json.loads(summ.read_text())
    h = load_params(STICKY).hash
    assert s["plant_hash"] == h and s["model_hash"] == default_params().hash
    with open(out, "rb") as f:
        md = next(m for m in make_reader(f).iter_metadata() if m.name == "gimbal_rt").metadata
    assert md["plant_hash"] == h and md["params_hash"] == default_params().hash


# ---------------------------------------------------------------------------- the family

# The family as issue 21 states it (not read from gimbal_rt.model.family).
MASS, INERTIA, COM = (0.75, 1.25), (0.75, 1.25), (0.9, 1.1)
VISCOUS, COULOMB, STATIC_RATIO, STRIBECK = (0.3, 3.0), (0.0, 0.15), (1.0, 1.5), (0.005, 0.05)
EPS = 1e-12  # relative: a factor multiplied in and divided out again


def _within(x: float, lo: float, hi: float) -> bool:
    return lo * (1 - EPS) - EPS <= x <= hi * (1 + EPS) + EPS


def _ratio(x: float, nominal: float) -> float:
    return 1.0 if nominal == 0.0 and x == 0.0 else x / nominal


def _check_member(path: Path) -> None:
    p, nom = load_params(path), default_params()
    for link, ref in zip(p.links, nom.links, strict=True):
        assert _within(_ratio(link.mass, ref.mass), *MASS), path
        for a, b in ((link.ixx, ref.ixx), (link.iyy, ref.iyy), (link.izz, ref.izz),
                     (link.ixz, ref.ixz)):
            assert _within(_ratio(a, b), *INERTIA), path
        for a, b in zip(link.com, ref.com, strict=True):
            assert _within(_ratio(a, b), *COM), path
        w = np.linalg.eigvalsh(np.array(link.inertia()))  # physical: PD, triangle inequality
        assert w[0] > 0 and w[2] <= w[0] + w[1] * (1 + EPS)
    f = p.friction
    v = f.viscous if f is not None else (p.viscous,) * 3
    c = f.coulomb if f is not None else (0.0,) * 3
    s = f.static if f is not None else (0.0,) * 3
    vs = f.stribeck_velocity if f is not None else (0.01,) * 3
    for i in range(3):
        assert _within(v[i] / nom.viscous, *VISCOUS)
        assert _within(c[i], *COULOMB)
        assert c[i] * (1 - EPS) <= s[i] <= 1.5 * c[i] * (1 + EPS)
        if s[i] > 0.0:
            assert _within(vs[i], *STRIBECK)
    assert p.gravity == nom.gravity


def test_plants_command_is_seeded_and_inside_the_family(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert main(["plants", "--n", "50", "--seed", "7", "--out", str(a), "--corners"]) == 0
    assert main(["plants", "--n", "50", "--seed", "7", "--out", str(b), "--corners"]) == 0
    assert main(["plants", "--n", "3", "--seed", "8", "--out", str(c)]) == 0
    capsys.readouterr()
    files = sorted(x.name for x in a.iterdir())
    assert len(files) == 54 and files == sorted(x.name for x in b.iterdir())
    assert all((a / n).read_bytes() == (b / n).read_bytes() for n in files)
    assert (a / "plant-000.toml").read_bytes() != (c / "plant-000.toml").read_bytes()
    for n in files:
        _check_member(a / n)
    for n in ("heavy-sticky", "heavy-smooth", "light-sticky", "light-smooth"):
        assert f"corner-{n}.toml" in files
    heavy = load_params(a / "corner-heavy-sticky.toml")
    assert heavy.link2.mass == pytest.approx(1.25 * default_params().link2.mass)
    assert heavy.friction is not None and heavy.friction.coulomb == (0.15, 0.15, 0.15)
    # the draws really spread over the family (not all at the nominal)
    masses = [load_params(a / f"plant-{i:03d}.toml").link1.mass for i in range(50)]
    assert np.ptp(masses) > 0.5 * (MASS[1] - MASS[0]) * default_params().link1.mass


def test_shipped_test_plants_are_members_of_the_family() -> None:
    for name in ("heavy", "light", "sticky"):
        _check_member(DATA / f"plant-{name}.toml")


@pytest.mark.parametrize(("argv", "words"), [
    (["--n", "-1"], "--n: must be in"),
    (["--seed", "-3"], "--seed: must be >= 0"),
    (["--n", "0"], "nothing to write"),
])
def test_plants_command_refuses_bad_arguments(tmp_path: Path, argv: list[str], words: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plants", "--out", str(tmp_path / "o"), *argv]) == 2
    _one_line(capsys.readouterr().err, "gimbal-rt plants: error:", words)
    assert not (tmp_path / "o").exists()
