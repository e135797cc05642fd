"""``gimbal-rt identify`` on the emulated drives behind the fieldbus master (virtual bus, the
hardware path of ``gimbal-rt sim``): a whole identification with its MCAP log and the refit
from that log, the refusal of a moving gimbal, a lowered limit crossed mid-excitation (a
quick stop naming it), and bad options. The run is 20 s of gimbal time (the shortest plan
with every phase; the default is 120 s)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.cycle.lifecycle import STATE_CODES, State
from gimbal_rt.log.reader import read_log
from gimbal_rt.model import default_params
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model.params import load_params


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code) if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    return int(code), out, err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.slow
def test_identify_on_the_embedded_drives_and_refit_from_its_log(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, log = tmp_path / "p.toml", tmp_path / "run.mcap"
    code, text, err = _run(["identify", "--out", str(out), "--duration", "20",
                            "--log", str(log)], capsys)
    assert code == 0, err
    ident, true = load_params(out), default_params()
    rng = np.random.default_rng(40)
    for q in rng.uniform(-np.pi, np.pi, (40, 3)):
        bt = dyn.mass_matrix(q, true)
        assert np.max(np.abs(dyn.mass_matrix(q, ident) - bt)) < 0.01 * np.max(np.diag(bt))
        gt = dyn.gravity_torque(q, true)
        assert np.max(np.abs(dyn.gravity_torque(q, ident) - gt)) < 0.01 * np.max(np.abs(gt))
    assert np.all(np.abs(np.array(ident.viscous_axes) - 1.0) < 0.02)
    assert ident.friction is None or max(ident.friction.coulomb) < 0.005
    header = out.read_text().splitlines()[0]
    assert header.startswith("# Identified by gimbal-rt identify")
    # the log has every cycle of the run; refitting it gives the same parameters
    data = read_log(log, frames=False)
    assert data.n > 15000
    assert data.metadata["kind"] == "identify" and "identify_segments" in data.metadata
    again = tmp_path / "again.toml"
    code, _, err = _run(["identify", "--from", str(log), "--out", str(again)], capsys)
    assert code == 0, err
    assert load_params(again) == ident


def _scenario(tmp_path: Path, qd: tuple[float, float, float]) -> Path:
    p = tmp_path / "moving.toml"
    p.write_text(f"duration = 1.0\n[initial]\nq = [0.0, 0.0, 0.0]\nqd = {list(qd)}\n")
    return p


def test_refused_while_moving(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p.toml"
    code, _, err = _run(["identify", "--out", str(out), "--duration", "20",
                         "--scenario", str(_scenario(tmp_path, (0.0, 0.0, 0.8)))], capsys)
    assert code == 2
    assert "moving" in _one_line(err)
    assert not out.exists()


@pytest.mark.parametrize("option, value, named", [
    ("--max-velocity", "0.6", "velocity limit"), ("--max-torque", "1.5", "torque limit")])
def test_lowered_limit_crossed_ends_in_a_quick_stop(
        option: str, value: str, named: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The multisine's response (velocity) and demand (torque) exceed these lowered limits
    within its first seconds, whatever the plan allows for (its moves and sweeps keep under
    the velocity limit)."""
    out, log = tmp_path / "p.toml", tmp_path / "stop.mcap"
    code, _, err = _run(["identify", "--out", str(out), option, value, "--log", str(log)],
                        capsys)
    assert code == 1
    line = _one_line(err)
    assert "quick stop" in line and named in line and f"> {value} " in line
    assert not out.exists()
    data = read_log(log, frames=False)
    state = data.field("state")
    stopped = STATE_CODES[State.QUICK_STOPPED]
    assert state[-1] == stopped
    first = int(np.flatnonzero(state == stopped)[0])
    # the stop came mid-excitation (after the hold), long before the plan's end
    assert STATE_CODES[State.MOVING] in set(state[:first].tolist())
    assert first < 8000
    # and the drives stopped applying torque
    assert np.all(data.field("tau")[first:] == 0.0)


@pytest.mark.parametrize("argv, culprit", [
    (["--from", "x.mcap", "--plant", "p.toml"], "--from"),
    (["--duration", "500"], "duration"),
    (["--max-velocity", "-1"], "limits.velocity"),
    (["--log", "run.txt"], "--log run.txt: expected a file ending in .mcap"),
])
def test_bad_options_one_line(argv: list[str], culprit: str, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str], monkeypatch: Any) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.mcap").write_bytes(b"")
    code, _, err = _run(["identify", "--out", str(tmp_path / "p.toml"), *argv], capsys)
    assert code == 2
    assert culprit in _one_line(err)
    assert not (tmp_path / "p.toml").exists()


@pytest.mark.parametrize("segments", [
    '[{"kind": "sweep", "start": 0, "end": 10, "axis": 7, "speed": 1.0, "fit": true}]',
    '[{"kind": "multisine", "start": 0, "end": 99999, "axis": -1, "speed": 0, "fit": true}]',
    '{"not": "a list"}',
])
def test_refit_refuses_a_log_whose_segments_are_not_its_own(
        segments: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from gimbal_rt.cycle.record import NCOL
    from gimbal_rt.log.sink import McapSink

    log = tmp_path / "bad.mcap"
    with McapSink(log, metadata={"kind": "identify", "identify_segments": segments},
                  mode="thread", lossless=True) as sink:
        for k in range(500):
            row = [0.0] * NCOL
            row[0] = float(k)
            sink.on_cycle(tuple(row))
    out = tmp_path / "p.toml"
    code, _, err = _run(["identify", "--from", str(log), "--out", str(out)], capsys)
    assert code == 2
    assert "identify_segments" in _one_line(err)
    assert not out.exists()
