"""``gimbal-rt commission`` (issue 22): identify, re-design, verify, on the busless model of a
fixed plant of the family (tests/data/plant-sticky.toml: the shipped model misses its
Coulomb and static friction and its masses), with the 20 s excitation the identify tests use
and a 6 s verification motion. It ends with the files ``run``'s config loader takes (the
service's own :func:`gimbal_rt.service.config.load_config`, which loads and checks the model
and gains it names) and the new model's pointing error, from the encoders, lower than the
old one's. Bad input: one line on stderr, exit 2, before anything moves (nothing written, no
log started)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from gimbal_rt.cli import main
from gimbal_rt.model.params import load_params
from gimbal_rt.service.config import load_config
from gimbal_rt.synthesis.gains import load_gains

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "tests" / "data" / "plant-sticky.toml"
# Measured (6 s): old (shipped model, shipped gains) 0.40 deg rms, new 0.003 deg rms. Asserted:
# the new at most half the old (the issue: lower), and within the Table 4.2 budget.
NEW_OVER_OLD = 0.5
NEW_BUDGET = 0.03  # deg


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code) if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    return int(code), out, err


def _pointing(text: str, label: str) -> float:
    m = re.search(rf"^  {label} model and gains: rms ([0-9.]+) deg", text, re.MULTILINE)
    assert m is not None, text
    return float(m.group(1))


@pytest.mark.slow
def test_commission_writes_what_run_takes_and_the_new_model_points_better(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "commissioned"  # made by commission
    code, text, err = _run(["commission", "--out-dir", str(out), "--bus", "none",
                            "--plant", str(PLANT), "--duration", "20",
                            "--verify-duration", "6"], capsys)
    assert code == 0, err
    old, new = _pointing(text, "old"), _pointing(text, "new")
    print(f"\ncommission on plant-sticky: pointing rms from the encoders, old {old:.5f} deg, "
          f"new {new:.5f} deg")
    assert new <= NEW_OVER_OLD * old, (old, new)
    assert new <= NEW_BUDGET, new
    # run's own config loader takes the snippet, and with it the files it names
    cfg = load_config(out / "service.toml")
    assert cfg.model.params is not None and cfg.model.gains is not None
    assert Path(cfg.model.params).resolve() == (out / "params.toml").resolve()
    assert Path(cfg.model.gains).resolve() == (out / "gains.toml").resolve()
    params = load_params(out / "params.toml")
    load_gains(out / "gains.toml", params)  # made for exactly that model
    assert params.link3.com[:2] == (0.0, 0.0)  # on its axis: what the LPV model needs
    assert (out / "params.toml").read_text().startswith("# Made by gimbal-rt commission")


def _bad_spec(tmp: Path) -> Path:
    p = tmp / "spec.toml"
    p.write_text("[controller.link1]\nsettling_time = -1.0\n")
    return p


def _wrong_gains(tmp: Path) -> Path:
    return ROOT / "tests" / "data" / "identified-heavy-gains.toml"  # for another model


@pytest.mark.parametrize("make, extra, culprit", [
    (None, ["--out-dir", "/proc/commission-h2"], "--out-dir"),
    ("file", [], "--out-dir"),
    (None, ["--spec", "SPEC"], "settling_time"),
    (None, ["--old-gains", "WRONG"], "--old-gains"),
    (None, ["--verify-duration", "1"], "--verify-duration"),
    (None, ["--duration", "500"], "duration"),
    (None, ["-i", "virtual"], "-i/-c"),
    (None, ["--bus", "external", "-i", "virtual", "--plant", str(PLANT)], "--plant"),
])
def test_bad_input_one_line_exit_2_before_anything_moves(
        make: str | None, extra: list[str], culprit: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str], monkeypatch: Any) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    if make == "file":
        out.write_text("not a folder")
    subst = {"SPEC": str(_bad_spec(tmp_path)), "WRONG": str(_wrong_gains(tmp_path))}
    extra = [subst.get(a, a) for a in extra]
    if "--out-dir" not in extra:
        extra = ["--out-dir", str(out), *extra]
    log = tmp_path / "run.mcap"
    code, _, err = _run(["commission", "--bus", "none", "--log", str(log), *extra], capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert culprit in lines[0], lines[0]
    assert not log.exists()  # nothing moved: the excitation's log was never started
    assert not (out.is_dir() and any(out.iterdir()))
