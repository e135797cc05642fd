"""Errors a user can cause, through the real entry points (``gimbal_rt.cli.main`` and
``drive_emulator.cli.main``): exit code 2, exactly one line on stderr naming the culprit, no
traceback, and (where it applies) nothing long started first: the bus was never opened, the
synthesis never ran, no output folder was made, an existing output file was not truncated.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

import gimbal_rt.fieldbus.master as master_mod
import gimbal_rt.sim.cli as sim_cli
import gimbal_rt.sim.scenario as scenario_mod
import gimbal_rt.synthesis.design as design_mod
from drive_emulator import cli as emulator_cli
from gimbal_rt.cli import main
from gimbal_rt.fieldbus.master import MasterError

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
SHORT = "duration = 0.02\nseed = 3\n[[setpoint]]\nat = 0.0\nq = [0.1, 0.0, 0.0]\n"


def run(argv: list[str], capsys: pytest.CaptureFixture[str],
        entry: Any = main) -> tuple[int, str, str]:
    try:
        code = entry(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return int(code), out, err


def one_line(err: str, *culprits: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for c in culprits:
        assert c in lines[0], (c, lines[0])
    return lines[0]


@pytest.fixture
def scenario(tmp_path: Path) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture
def buses(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Every python-can bus opened (the embedded drives' and the master's)."""
    opened: list[dict[str, Any]] = []
    real = can.Bus

    def spy(*args: Any, **kwargs: Any) -> Any:
        opened.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(can, "Bus", spy)
    return opened


@pytest.fixture
def no_bus(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Opening a bus fails the test at once (so a missing check cannot start a long run)."""
    opened: list[dict[str, Any]] = []

    def refuse(*args: Any, **kwargs: Any) -> Any:
        opened.append(kwargs)
        raise AssertionError(f"a bus was opened: {kwargs}")

    monkeypatch.setattr(can, "Bus", refuse)
    return opened


# ---------------------------------------------------------------------------- gimbal-rt sim


def test_a_good_run_opens_the_bus_and_writes_the_summary(
        scenario: Path, tmp_path: Path, buses: list[dict[str, Any]],
        capsys: pytest.CaptureFixture[str]) -> None:
    """The positive control of the side-effect checks below: the spy sees the buses."""
    summary = tmp_path / "summary.json"
    code, out, err = run(["sim", str(scenario), "--summary", str(summary)], capsys)
    assert code == 0, err
    assert len(buses) == 2 and summary.read_text().startswith("{")


@pytest.mark.parametrize("where", ["no-such-dir/s.json", "."])
def test_summary_that_cannot_be_written_is_refused_before_the_run(
        where: str, scenario: Path, tmp_path: Path, no_bus: list[dict[str, Any]],
        capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / where
    code, out, err = run(["sim", str(scenario), "--summary", str(target)], capsys)
    assert code == 2
    one_line(err, "gimbal-rt sim: error: --summary", str(target), "cannot write")
    assert no_bus == [] and out == ""  # the run never started
    assert not (tmp_path / "no-such-dir").exists()


@pytest.mark.parametrize("gains_text, words", [
    (None, "cannot read"),
    ("format = 1\nparams_hash = \"0123\"\n", "params_hash"),
    ("not toml [", "not valid TOML"),
])
def test_bad_gains_file_is_refused_before_the_bus_opens(
        gains_text: str | None, words: str, tmp_path: Path, no_bus: list[dict[str, Any]],
        capsys: pytest.CaptureFixture[str]) -> None:
    gains = tmp_path / "g.toml"
    if gains_text is not None:
        gains.write_text(gains_text)
    path = tmp_path / "s.toml"
    path.write_text(SHORT + '[controller]\ngains = "g.toml"\n')
    summary = tmp_path / "summary.json"
    summary.write_text("the previous run's summary\n")
    code, out, err = run(["sim", str(path), "--summary", str(summary)], capsys)
    assert code == 2
    one_line(err, f"{path}: controller.gains: {gains}", words)
    assert no_bus == [] and out == ""
    assert summary.read_text() == "the previous run's summary\n"  # checked, not truncated


def test_record_larger_than_memory_is_refused_before_the_bus_opens(
        tmp_path: Path, no_bus: list[dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sim_cli, "_available_memory", lambda: 10**9)  # a 1 GB machine
    path = tmp_path / "long.toml"
    path.write_text("duration = 10000.0\n")  # 1e7 cycles x >= 38 float64 columns >= 3 GB
    code, out, err = run(["sim", str(path)], capsys)
    assert code == 2
    one_line(err, f"{path}: duration: 10000 s needs a", "GB per-cycle record",
             "1.0 GB of memory available")
    assert no_bus == [] and out == ""


def test_memory_error_is_one_line(scenario: Path, monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    def oom(path: Any) -> Any:
        raise MemoryError("Unable to allocate 29.8 GiB for an array with shape (100000000, 40)")

    monkeypatch.setattr(scenario_mod, "load_scenario", oom)
    code, _, err = run(["sim", str(scenario)], capsys)
    assert code == 2
    one_line(err, "gimbal-rt sim: error: out of memory (Unable to allocate 29.8 GiB")


def test_master_error_is_one_line_naming_the_node(
        scenario: Path, buses: list[dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def no_boot(self: Any) -> None:
        raise MasterError("node(s) [2] sent no boot-up after NMT reset communication")

    monkeypatch.setattr(master_mod.Cia402Master, "start", no_boot)
    code, _, err = run(["sim", str(scenario)], capsys)
    assert code == 2
    one_line(err, "gimbal-rt sim: error: node(s) [2] sent no boot-up")
    assert len(buses) == 2  # it got as far as the bus


def test_unknown_can_interface_is_one_line_naming_it(
        scenario: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["sim", str(scenario), "-i", "nosuchiface", "-c", "x"], capsys)
    assert code == 2  # protocol.bus.BusError (or python-can's CanInterfaceNotImplementedError)
    one_line(err, "gimbal-rt sim: error: ", "nosuchiface")


def test_bus_that_cannot_open_is_one_line_naming_it(
        scenario: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["sim", str(scenario), "-i", "socketcan", "-c", "nosuchcan0"], capsys)
    assert code == 2  # the socket's OSError (no such device / no CAN here), as a BusError
    one_line(err, "gimbal-rt sim: error: ", "socketcan", "nosuchcan0")


def test_can_error_from_the_master_is_one_line(
        scenario: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def dead(self: Any, *args: Any, **kwargs: Any) -> None:
        raise can.CanOperationError("Transmit buffer full")

    monkeypatch.setattr(master_mod.Cia402Master, "start", dead)
    code, _, err = run(["sim", str(scenario), "-i", "virtual", "-c", "cli-errors"], capsys)
    assert code == 2
    one_line(err, "gimbal-rt sim: error: bus virtual channel cli-errors: Transmit buffer full")


def test_bad_scenario_names_file_and_key(tmp_path: Path, no_bus: list[dict[str, Any]],
                                         capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.toml"
    path.write_text("duration = 1.0\n[[fault]]\naxis = 1\nsensor = 'position'\nstart = 0.0\n"
                    "gain = 0.0\n")
    code, out, err = run(["sim", str(path)], capsys)
    assert code == 2
    one_line(err, f"gimbal-rt sim: error: {path}: fault[0].gain:")
    assert no_bus == [] and out == ""


@pytest.mark.parametrize("argv, words", [
    (["sim"], "gimbal-rt sim: error: the following arguments are required: scenario"),
    (["sim", "x.toml", "--bus", "cable"], "gimbal-rt sim: error: argument --bus"),
    (["synth", "--bogus"], "gimbal-rt: error: unrecognized arguments: --bogus"),
    (["nosuch"], "gimbal-rt: error: argument COMMAND: invalid choice: 'nosuch'"),
])
def test_usage_errors_are_one_line(argv: list[str], words: str,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(argv, capsys)
    assert code == 2
    one_line(err, words)


def test_the_process_prints_one_line_and_no_traceback(tmp_path: Path, scenario: Path) -> None:
    """The same through a real ``gimbal-rt`` process (python -m gimbal_rt.cli)."""
    target = tmp_path / "no-dir" / "s.json"
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "sim", str(scenario),
                        "--summary", str(target)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 2 and r.stdout == ""
    one_line(r.stderr, "--summary", str(target))


# ---------------------------------------------------------------------------- gimbal-rt synth


@pytest.fixture
def no_synthesis(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        raise AssertionError("the synthesis started")

    monkeypatch.setattr(design_mod, "synthesize", spy)
    return calls


def _params(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / "gimbal_rt" / "data" / "gimbal_params.toml").read_text()
    assert old in text
    path = tmp_path / "p.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, key_what", [
    ("mass = 1.624", "mass = -1.624", "link2.mass: must be > 0"),
    ("mass = 1.624", 'mass = "heavy"', "link2.mass: expected a number"),
    ("mass = 1.624", "masse = 1.624", "link2: unknown key(s) masse"),
    ("izz = 0.0018648", "izz = 0.01", "link3: inertia violates the triangle inequality"),
    ("[environment]", "[environ]", "unknown key(s) environ"),
    ("[link1]", "[link1", "not valid TOML"),
])
def test_synth_params_errors_read_file_key_what(
        old: str, new: str, key_what: str, tmp_path: Path, no_synthesis: list[int],
        capsys: pytest.CaptureFixture[str]) -> None:
    path = _params(tmp_path, old, new)
    code, out, err = run(["synth", "--params", str(path)], capsys)
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"gimbal-rt synth: error: {path}: "), line
    assert key_what in line and line.count(str(path)) == 1, line
    assert no_synthesis == [] and out == ""


def test_synth_missing_params_file(tmp_path: Path, no_synthesis: list[int],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "none.toml"
    code, _, err = run(["synth", "--params", str(path)], capsys)
    assert code == 2
    assert one_line(err) == f"gimbal-rt synth: error: {path}: cannot read (No such file or " \
                            "directory)"


def test_synth_spec_errors_name_the_file(tmp_path: Path, no_synthesis: list[int],
                                         capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text("[controller.link2]\ncone_deg = 0.0\n")
    code, _, err = run(["synth", "--spec", str(spec)], capsys)
    assert code == 2
    one_line(err, f"gimbal-rt synth: error: {spec}: controller.link2.cone_deg:")
    assert no_synthesis == []


def test_synth_out_that_cannot_be_written_is_refused_before_the_synthesis(
        tmp_path: Path, no_synthesis: list[int], capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "no-dir" / "gains.toml"
    code, stdout, err = run(["synth", "--out", str(out)], capsys)
    assert code == 2
    one_line(err, f"gimbal-rt synth: error: --out {out}: cannot write")
    assert no_synthesis == [] and stdout == ""


# ---------------------------------------------------------------------------- gimbal-rt demo


def test_demo_reads_every_scenario_before_the_first_run(
        tmp_path: Path, no_bus: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "scenarios"
    folder.mkdir()
    for name in ("table-4-2-faults-ftc.toml", "table-4-2-ftc.toml"):
        (folder / name).write_text((SCENARIOS / name).read_text())
    bad = folder / "table-4-2-faults-noftc.toml"  # the last one the demo runs
    bad.write_text((SCENARIOS / bad.name).read_text().replace("[[fault]]", "[[faults]]", 1))
    out = tmp_path / "out"
    code, stdout, err = run(["demo", "--out", str(out), "--scenarios", str(folder)], capsys)
    assert code == 2
    one_line(err, f"gimbal-rt demo: error: {bad}: faults: unknown key")
    assert no_bus == [] and stdout == "" and not out.exists()


# ---------------------------------------------------------------------------- drive-emulator


@pytest.fixture
def never_opened(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        raise AssertionError("the bus was opened")

    monkeypatch.setattr(emulator_cli, "open_bus", spy)
    return calls


@pytest.mark.parametrize("argv, words", [
    (["--duration", "1e12"], "--duration: must be in (0, 1e+07] s, got 1000000000000.0"),
    (["--duration", "inf"], "--duration: must be in (0, 1e+07] s, got inf"),
    (["--duration", "0"], "--duration: must be in (0, 1e+07] s, got 0.0"),
    (["--scenario", str(SCENARIOS / "table-4-2.toml"), "--period", "0.002"],
     "--period: the scenario"),
    (["--nodes", "1", "1"], "nodes must be distinct"),
])
def test_drive_emulator_refuses_before_the_bus_opens(
        argv: list[str], words: str, never_opened: list[int],
        capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(argv, capsys, emulator_cli.main)
    assert code == 2
    one_line(err, f"drive-emulator: error: {words}")
    assert never_opened == [] and out == ""


def test_drive_emulator_usage_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["--duration", "soon"], capsys, emulator_cli.main)
    assert code == 2
    one_line(err, "drive-emulator: error: argument --duration: invalid float value: 'soon'")


@pytest.mark.usefixtures("keep_signals")
def test_drive_emulator_bus_dying_while_running_is_one_line(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    def dead(self: Any, stop: Any) -> None:
        raise can.CanOperationError("Network is down")

    monkeypatch.setattr(emulator_cli.DriveEmulator, "serve", dead)
    code, _, err = run(["-i", "virtual", "-c", "emu-dies", "--duration", "1"], capsys,
                       emulator_cli.main)
    assert code == 2
    one_line(err, "drive-emulator: error: bus virtual 'emu-dies': Network is down")


def test_demo_out_that_is_a_file_is_refused_before_the_first_run(
        tmp_path: Path, no_bus: list[dict[str, Any]], capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.write_text("not a folder\n")
    code, stdout, err = run(["demo", "--out", str(out)], capsys)
    assert code == 2
    one_line(err, f"gimbal-rt demo: error: {out}: File exists")
    assert no_bus == [] and stdout == "" and out.read_text() == "not a folder\n"
