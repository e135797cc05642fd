"""replay --verify: bit for bit on sim logs (embedded and busless), fails naming the cycle and
field on a log with one measured input changed; --gains/--out what-if."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.sim.scenario import load_scenario

from helpers.logs import copy_log, copy_log_with_change, short_scenario

SCENARIO = short_scenario("replay-test", 1.0, "lpv-ftc", seed=5, goal=((1.0, 1.0, 0.0), 0.8),
                          fault={"axis": 2, "sensor": "velocity", "start": 0.3, "end": 0.7,
                                 "offset": 0.1})


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("replay")
    (tmp / "s.toml").write_text(SCENARIO)
    sc = load_scenario(tmp / "s.toml")
    out = {}
    for name, bus in (("embedded", True), ("busless", False)):
        out[name] = tmp / f"{name}.mcap"
        run_scenario_logged(sc, bus=bus, out=out[name])
    return out


@pytest.mark.parametrize("which", ["embedded", "busless"])
def test_replay_verify_passes_on_sim_logs(logs: dict[str, Path], which: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(logs[which]), "--verify"]) == 0
    assert "1000 cycles identical" in capsys.readouterr().out


def test_replay_verify_fails_naming_the_cycle_of_a_changed_input(
        logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.mcap"
    copy_log_with_change(logs["busless"], bad, 537)  # q_meas[1]
    assert main(["replay", str(bad), "--verify"]) == 1
    err = capsys.readouterr().err
    assert "DIFFERS at cycle 537:" in err, err
    assert "q_hat" in err or "tau" in err, err


def test_replay_with_other_gains_writes_what_if_log(logs: dict[str, Path], tmp_path: Path
                                                    ) -> None:
    scen = Path(__file__).resolve().parent.parent / "scenarios" / "gains"
    other = sorted(scen.glob("*.toml"))
    assert other, "scenarios/gains holds gains files"
    out = tmp_path / "whatif.mcap"
    assert main(["replay", str(logs["busless"]), "--gains", str(other[0]), "--out",
                 str(out)]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        md = next(m for m in reader.iter_metadata() if m.name == "gimbal_rt").metadata
        n = sum(1 for _ in reader.iter_messages(topics=["/gimbal/cycle"]))
    assert md["kind"] == "replay" and md["gains_path"] == str(other[0]) and n == 1000


def test_replay_refuses_bad_input_with_one_line(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.mcap").write_bytes(b"not mcap at all")
    assert main(["replay", str(tmp_path / "x.mcap"), "--verify"]) == 2
    assert main(["replay", str(tmp_path / "missing.mcap"), "--verify"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "x.mcap" in err[0] and "missing.mcap: no such file" in err[1]


DRIVE_PID = short_scenario("replay-drive-pid", 0.6, "drive-pid", seed=3,
                           setpoint=(0.1, (0.2, -0.1, 0.3)))


@pytest.mark.parametrize("bus", [False, True], ids=["busless", "embedded"])
def test_replay_of_a_position_mode_log_compares_the_targets(
        tmp_path: Path, bus: bool, capsys: pytest.CaptureFixture[str]) -> None:
    """Mode "drive-pid": the cycle sends position targets (q_ref), the drives' cascades close
    the loop and report the torque (the row's tau, an input to replay): --verify passes, and
    fails naming the cycle on a copy whose logged target differs."""
    (tmp_path / "s.toml").write_text(DRIVE_PID)
    log = tmp_path / "dp.mcap"
    run_scenario_logged(load_scenario(tmp_path / "s.toml"), bus=bus, out=log)
    assert main(["replay", str(log), "--verify"]) == 0, capsys.readouterr().err
    assert "600 cycles identical" in capsys.readouterr().out
    bad = tmp_path / "bad.mcap"
    copy_log_with_change(log, bad, 321, field="q_ref")  # q_ref[1]
    assert main(["replay", str(bad), "--verify"]) == 1
    err = capsys.readouterr().err
    assert "DIFFERS at cycle 321: q_ref[1]" in err, err


def test_replay_stops_before_a_quick_stop_of_the_loops_own_timing(
        logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A quick stop for a stalled loop is a wall-clock event: replay verifies the cycles
    before it and says where and why it stopped (a log edited to hold one, at cycle 600)."""
    from gimbal_rt.log.channels import encode_event

    src, dst = logs["busless"], tmp_path / "stopped.mcap"
    cause = "loop: stalled, 30 cycles missed in a row (the last stall 31.0 ms)"
    copy_log(src, dst, extra=[("/gimbal/events", 600_000_000,
                               encode_event(600, 0.6, "quick_stop", {"cause": cause}))])
    assert main(["replay", str(dst), "--verify"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "600 cycles identical" in out and "up to cycle 599 only" in out, out
    assert cause in out, out
