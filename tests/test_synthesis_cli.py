"""``gimbal-rt synth``: table, gains file, exit code 2 naming link, vertex and constraint."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from gimbal_rt.model import default_params
from gimbal_rt.synthesis.cli import register
from gimbal_rt.synthesis.gains import load_gains


def synth(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="gimbal-rt")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["synth", *argv])
    code: int = args.func(args)
    return code


def test_synth_writes_a_loadable_gains_file_and_prints_the_table(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "gains.toml"
    assert synth(["--out", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("Controllers", "Observers", "slowest", "neg.theta_max", "pos.theta_min",
                 "observer_position", "gravity-input", f"wrote {out}"):
        assert word in text
    g = load_gains(out, default_params())
    assert g.controller.k1.shape == (3,)


def test_infeasible_spec_exits_2_naming_link_vertex_constraint(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text("[controller.link3]\nsettling_time = 0.001\nmax_pole_speed = 1000.0\n")
    out = tmp_path / "gains.toml"
    assert synth(["--spec", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "controller link 3" in err and "decay" in err and "maximum pole speed" in err
    assert not out.exists()


def test_solver_infeasible_spec_names_the_vertex(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text("[controller.link1]\nsettling_time = 0.1\nmax_pole_speed = 41.0\n")
    assert synth(["--spec", str(spec), "-q"]) == 2
    err = capsys.readouterr().err
    assert "link 1" in err and "vertex theta1_m" in err


def test_bad_inputs_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert synth(["--params", str(tmp_path / "none.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    spec = tmp_path / "spec.toml"
    spec.write_text("[controller.link2]\ncone_deg = 0.0\n")
    assert synth(["--spec", str(spec)]) == 2
    assert "controller.link2.cone_deg" in capsys.readouterr().err
