"""The controller's model is chosen apart from the plant, once, and handed down (issue 21):
``sim --params / --gains``, ``[model]`` in the service config, ``run --params / --gains``, the
log's metadata, and replay rebuilding the model the log names.

The model under test is tests/data/model-scaled.toml: the shipped parameters with every mass
and inertia-tensor component x 1.2. Physics, not the code, gives the expected figures: the
mass matrix and the gravity torque are linear in the masses and inertias, so the model's
feed-forward at rest, B(q) qdd + g(q), is exactly 1.2 x the shipped one and each observer's
input gain b = 1 / B_ii exactly 1 / 1.2 x. Its gains (tests/data/model-scaled-gains.toml) were
designed for it by ``gimbal-rt synth --params`` (a fresh design takes tens of seconds).
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.model import default_params, load_params
from gimbal_rt.service.config import ConfigError, load_config
from gimbal_rt.service.spec import build_spec, load_model
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict
from gimbal_rt.synthesis.gains import load_gains

from helpers.logs import copy_log

DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parent.parent
SCALED = DATA / "model-scaled.toml"
SCALED_GAINS = DATA / "model-scaled-gains.toml"
ROBUST_GAINS = ROOT / "gimbal_rt" / "data" / "robust-gains.toml"  # for the shipped model
RATIO = 1.2
# A held pose with link 2 off vertical, so that its gravity torque is far from zero.
HOLD = {"name": "hold", "duration": 0.05, "seed": 3, "initial": {"q": [0.2, 0.6, 0.1]},
        "controller": {"mode": "lpv-ftc", "feedforward": True}}  # SCENARIO's table
SCENARIO = """name = "hold"
duration = 0.05
seed = 3
[initial]
q = [0.2, 0.6, 0.1]
[controller]
mode = "lpv-ftc"
feedforward = true
"""


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return int(code or 0), out, err


def _one_line(err: str, *culprits: str) -> None:
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for c in culprits:
        assert c in lines[0], (c, lines[0])


def _metadata(path: Path) -> dict[str, str]:
    md: dict[str, str] = {}
    with open(path, "rb") as f:
        for rec in make_reader(f).iter_metadata():
            if rec.name == "gimbal_rt":
                md.update(rec.metadata)
    return md


def _first_tau(path: Path) -> list[float]:
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(topics=["/gimbal/cycle"]):
            row = json.loads(m.data)
            if row["cycle"] == 0:
                return [float(x) for x in row["tau"]]
    raise AssertionError(f"{path}: no cycle 0")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short held run with the scaled model and its gains, one with the shipped ones, both
    through ``gimbal-rt sim --bus none --out --summary`` (the plant: the shipped gimbal)."""
    d = tmp_path_factory.mktemp("apart")
    sc = d / "hold.toml"
    sc.write_text(SCENARIO)
    out: dict[str, Path] = {"dir": d}
    for name, extra in (("scaled", ["--params", str(SCALED), "--gains", str(SCALED_GAINS)]),
                        ("shipped", [])):
        log, summary = d / f"{name}.mcap", d / f"{name}.json"
        assert main(["sim", str(sc), "--bus", "none", "--out", str(log), "--summary",
                     str(summary), *extra]) == 0
        out[name], out[f"{name}_summary"] = log, summary
    return out


def test_a_model_passed_at_the_top_reaches_every_consumer(runs: dict[str, Path]) -> None:
    scaled, shipped = load_params(SCALED), default_params()
    assert scaled.hash != shipped.hash
    # summary and log metadata: the model named, the plant still the shipped gimbal
    s = json.loads(runs["scaled_summary"].read_text())
    assert s["model_hash"] == scaled.hash and s["plant_hash"] == shipped.hash
    md = _metadata(runs["scaled"])
    assert md["params_hash"] == scaled.hash and md["params_path"] == str(SCALED)
    assert md["plant_hash"] == shipped.hash
    from gimbal_rt.model.params import params_from_dict

    assert params_from_dict(tomllib.loads(md["params_toml"])) == scaled
    md0 = _metadata(runs["shipped"])
    assert md0["params_hash"] == shipped.hash and md0["params_path"] == ""
    # the gains loaded: the file's, designed for the scaled model (its observers' b included)
    g_file = tomllib.loads(SCALED_GAINS.read_text())
    g_log = tomllib.loads(md["gains_toml"])
    assert g_log["params_hash"] == g_file["params_hash"] == scaled.hash
    assert g_log["observer"] == g_file["observer"] and g_log["controller"] == g_file["controller"]
    # the controller's torque changed with the model alone (same plant, seed and start)
    assert _first_tau(runs["scaled"]) != _first_tau(runs["shipped"])


def test_the_runner_hands_the_model_to_feedforward_gains_and_observers() -> None:
    """SimRunner(params=, gains=), the API other tests run an identified model through."""
    scaled = load_params(SCALED)
    sc = scenario_from_dict(HOLD, "hold")
    a = SimRunner(sc, params=scaled, gains=load_gains(SCALED_GAINS, scaled), record=False)
    b = SimRunner(sc, record=False)  # the shipped model and gains
    assert a.params is scaled and a.spec.params is scaled and a.gains.params_hash == scaled.hash
    ffa, ffb = a.cycle.feedforward, b.cycle.feedforward
    assert ffa is not None and ffb is not None and ffa.params is scaled
    # at rest (no friction, no Coriolis) tau_ff = B(q) qdd + g(q): linear in the masses
    q, zero, qdd = np.array([0.2, 0.6, 0.1]), np.zeros(3), np.array([1.0, -0.5, 2.0])
    ta, tb = np.zeros(3), np.zeros(3)
    ffa.compute(q, zero, qdd, ta)
    ffb.compute(q, zero, qdd, tb)
    assert np.all(np.abs(tb) > 1e-3)
    np.testing.assert_allclose(ta, RATIO * tb, rtol=1e-9)
    assert b.params.hash == default_params().hash and b.gains.params_hash == b.params.hash
    fa, fb = a.cycle.ftc, b.cycle.ftc
    assert fa is not None and fb is not None
    for axa, axb in zip(fa.axes, fb.axes, strict=True):
        assert axa.b == pytest.approx(axb.b / RATIO, rel=1e-9)  # b = 1 / B_ii
    # the plant is the scenario's (shipped), whatever the model
    assert a.hardware.plant.params.hash == default_params().hash  # type: ignore[attr-defined]


def test_a_log_replays_with_the_model_it_names_and_is_refused_without_it(
        runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    log = runs["scaled"]
    code, out, err = _run(["replay", str(log), "--verify"], capsys)
    assert code == 0, err
    assert "identical to the log, bit for bit" in out
    stripped = runs["dir"] / "no-model.mcap"
    copy_log(log, stripped, metadata=lambda m: {k: v for k, v in m.items()
                                                if k != "params_toml"})
    code, out, err = _run(["replay", str(stripped), "--verify"], capsys)
    assert code == 2 and out == ""
    _one_line(err, str(stripped), "params_toml", load_params(SCALED).hash)
    # a log of the shipped model made before the model was recorded still replays
    old = runs["dir"] / "old-shipped.mcap"
    copy_log(runs["shipped"], old, metadata=lambda m: {k: v for k, v in m.items()
                                                       if k not in ("params_toml",
                                                                    "params_path")})
    code, out, err = _run(["replay", str(old), "--verify"], capsys)
    assert code == 0, err


def test_bad_model_files_on_sim_are_refused_before_the_bus_opens(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[Any] = []
    monkeypatch.setattr(can, "Bus", lambda *a, **k: opened.append(k))
    sc = tmp_path / "s.toml"
    sc.write_text(SCENARIO)
    bad = tmp_path / "bad.toml"
    bad.write_text(SCALED.read_text().replace("mass = 1.9488", "mass = -1.0"))
    code, out, err = _run(["sim", str(sc), "--params", str(bad)], capsys)
    assert code == 2 and out == ""
    _one_line(err, "--params", str(bad), "link2.mass")
    # the scaled model's gains are not the shipped model's: refused, naming the option
    code, out, err = _run(["sim", str(sc), "--gains", str(SCALED_GAINS)], capsys)
    assert code == 2 and out == ""
    _one_line(err, "--gains", str(SCALED_GAINS), "params_hash")
    # a scenario's gains for the shipped model under --params: refused (never mixed) ...
    sg = tmp_path / "sg.toml"
    sg.write_text(SCENARIO + f'gains = "{ROBUST_GAINS}"\n')
    code, out, err = _run(["sim", str(sg), "--params", str(SCALED)], capsys)
    assert code == 2 and out == ""
    _one_line(err, str(sg), "controller.gains", "params_hash")
    assert opened == []
    # ... and --gains goes over them (CLI over scenario): the run starts and ends
    summary = tmp_path / "s.json"
    code, out, err = _run(["sim", str(sg), "--bus", "none", "--params", str(SCALED),
                           "--gains", str(SCALED_GAINS), "--summary", str(summary)], capsys)
    assert code == 0, err
    assert json.loads(summary.read_text())["model_hash"] == load_params(SCALED).hash


def _service(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "svc.toml"
    p.write_text(body)
    return p


def test_service_model_section_precedence_and_refusals(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(SCALED, tmp_path / "m.toml")
    shutil.copy(SCALED_GAINS, tmp_path / "g.toml")
    scaled = load_params(SCALED)
    cfg = load_config(_service(tmp_path, '[model]\nparams = "m.toml"\ngains = "g.toml"\n'))
    assert cfg.model.params == str(tmp_path / "m.toml")  # relative to the config file
    m = load_model(cfg)
    assert m.params == scaled and m.gains.params_hash == scaled.hash
    assert m.params_path == str(tmp_path / "m.toml")
    # the command line over the config; nothing given: the shipped model and gains
    shipped_file = ROOT / "gimbal_rt" / "data" / "gimbal_params.toml"
    m2 = load_model(cfg, str(shipped_file), str(ROBUST_GAINS))
    assert m2.params.hash == default_params().hash and m2.gains_path == str(ROBUST_GAINS)
    m3 = load_model(load_config(None))
    assert m3.params.hash == default_params().hash and m3.params_path is None
    assert m3.gains.params_hash == default_params().hash
    # the spec and the log metadata carry the model decided
    from gimbal_rt.log.meta import service_metadata

    spec = build_spec(cfg, m.gains, m.params)
    assert spec.params is m.params
    md = service_metadata(spec, "", str(cfg.source), None, None, m.params_path)
    assert md["params_hash"] == scaled.hash and md["params_path"] == m.params_path
    # bad files: refused at load, naming the config file, the key and the bad entry
    (tmp_path / "bad.toml").write_text(SCALED.read_text().replace("mass = 1.9488",
                                                                  "mass = -1.0"))
    with pytest.raises(ConfigError) as err:
        load_config(_service(tmp_path, '[model]\nparams = "bad.toml"\n'))
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'svc.toml'}: model.params: ") and "link2.mass" in msg
    with pytest.raises(ConfigError, match=r"svc.toml: model.params: .*absent.toml: cannot read"):
        load_config(_service(tmp_path, '[model]\nparams = "absent.toml"\n'))
    with pytest.raises(ConfigError, match="model.gains: .*params_hash"):
        load_config(_service(tmp_path, '[model]\ngains = "g.toml"\n'))  # not the shipped's
    with pytest.raises(ConfigError, match="model.gains: give either"):
        load_config(_service(tmp_path, '[model]\nparams = "m.toml"\ngains = "g.toml"\n'
                                       '[controller]\ngains = "g.toml"\n'))
    # [controller] gains, the old name, still works alone
    old = load_config(_service(tmp_path, f'[controller]\ngains = "{ROBUST_GAINS}"\n'))
    assert old.model.gains == str(ROBUST_GAINS)
    # gimbal-rt run: a bad --params is one line, exit 2, before anything opens
    opened: list[Any] = []
    monkeypatch.setattr(can, "Bus", lambda *a, **k: opened.append(k))
    good = _service(tmp_path, '[bus]\ninterface = "virtual"\n')
    code, out, err = _run(["run", "--config", str(good), "--no-log", "--params",
                           str(tmp_path / "bad.toml")], capsys)
    assert code == 2
    _one_line(err, "--params", str(tmp_path / "bad.toml"), "link2.mass")
    code, out, err = _run(["run", "--config", str(good), "--no-log", "--gains",
                           str(tmp_path / "g.toml")], capsys)
    assert code == 2
    _one_line(err, "--gains", "params_hash")
    assert opened == []
