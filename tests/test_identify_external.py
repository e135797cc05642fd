"""``gimbal-rt identify --bus external -i udp_multicast``: the master against a ``drive-emulator
--plant F`` process already on the bus (two processes in a private network namespace,
``unshare -rn``: loopback only; this file is the driver there, as in
tests/test_controlled_stop.py) identifies the plant as well as the embedded drives do: each
figure's error against the true plant (mass matrix over 40 random poses, gravity torque,
viscous, Coulomb) within twice the embedded run's, same plant, same 20 s excitation, in the
same test. A bus without drives is one line and exit 2 before anything moves."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model.params import GimbalParams, load_params

from helpers.netns import LO_MULTICAST, driver_result, needs_msgpack, needs_unshare, run_in_netns
from helpers.procs import Proc

ROOT = Path(__file__).resolve().parent.parent
PLANT = ROOT / "tests" / "data" / "plant-heavy.toml"
DURATION = "20"


def driver(out: Path) -> None:
    """In the namespace: the drive process, then ``identify`` against it; the result as JSON."""
    log = out.parent / "processes.log"
    res: dict[str, object] = {}
    emu = Proc("emu", [sys.executable, "-m", "drive_emulator.cli", "-i", "udp_multicast",
                       "--plant", str(PLANT), "--duration", "900"], log)
    try:
        res["emulator_up"] = emu.wait_line("drive-emulator: nodes", 30)
        r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "identify", "--bus",
                            "external", "-i", "udp_multicast", "--duration", DURATION,
                            "--out", str(out.parent / "external.toml")],
                           capture_output=True, text=True, timeout=800, cwd=ROOT)
        res.update(code=r.returncode, stdout=r.stdout[-4000:], stderr=r.stderr[-2000:])
    finally:
        emu.stop(signal.SIGTERM)
        res["emulator"] = emu.lines[-20:]
        out.write_text(json.dumps(res, indent=1))


def _errors(true: GimbalParams, ident: GimbalParams) -> dict[str, float]:
    """Mass matrix (max entry error / max diagonal entry) and gravity (max error / max |g|)
    over 40 random poses; viscous (worst relative), Coulomb (worst absolute, N m)."""
    rng = np.random.default_rng(40)
    eb = eg = 0.0
    for q in rng.uniform(-np.pi, np.pi, (40, 3)):
        bt = dyn.mass_matrix(q, true)
        eb = max(eb, float(np.max(np.abs(dyn.mass_matrix(q, ident) - bt)) / np.max(np.diag(bt))))
        gt = dyn.gravity_torque(q, true)
        eg = max(eg, float(np.max(np.abs(dyn.gravity_torque(q, ident) - gt))
                           / np.max(np.abs(gt))))
    tv = np.array(true.viscous_axes)
    ev = float(np.max(np.abs(np.array(ident.viscous_axes) - tv) / tv))
    assert true.friction is not None and ident.friction is not None
    ec = float(np.max(np.abs(np.array(ident.friction.coulomb) - np.array(true.friction.coulomb))))
    return {"mass": eb, "gravity": eg, "viscous": ev, "coulomb": ec}


@pytest.mark.slow
@needs_unshare
@needs_msgpack
def test_external_drive_process_identifies_as_the_embedded_drives(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    emb_out = tmp_path / "embedded.toml"
    assert main(["identify", "--bus", "embedded", "--plant", str(PLANT), "--duration",
                 DURATION, "--out", str(emb_out)]) == 0
    capsys.readouterr()
    res, why = driver_result(__file__, tmp_path / "result.json", timeout=900)
    assert res["emulator_up"] and res["code"] == 0, why
    assert "held-out prediction rms, identified" in str(res["stdout"]), why
    true = load_params(PLANT)
    emb = _errors(true, load_params(emb_out))
    ext = _errors(true, load_params(tmp_path / "external.toml"))
    print(f"\nidentify errors, embedded {emb}, external {ext}")
    for k, v in ext.items():
        assert v <= 2.0 * emb[k], (k, ext, emb, why)
    # and within the limits on a fixed plant
    assert ext["mass"] < 0.05 and ext["gravity"] < 0.05 and ext["viscous"] < 0.10, ext


@needs_unshare
@needs_msgpack
def test_external_without_drives_is_one_line_and_exit_2(tmp_path: Path) -> None:
    out = tmp_path / "p.toml"
    r = run_in_netns(f"{LO_MULTICAST}; exec {sys.executable} -m gimbal_rt.cli identify "
                     f"--bus external -i udp_multicast --duration 20 --out {out}", timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("gimbal-rt identify: error: node 1, boot"), r.stderr
    assert not out.exists()


@pytest.mark.parametrize("argv, culprit", [
    (["--bus", "external"], "--bus external: give the bus"),
    (["--bus", "none", "-i", "udp_multicast"], "-i/-c: only with --bus external"),
    (["--bus", "external", "-i", "virtual", "--plant", str(PLANT)], "--plant: not with"),
])
def test_bus_options_refused_one_line(argv: list[str], culprit: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p.toml"
    assert main(["identify", "--out", str(out), *argv]) == 2
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and culprit in lines[0] and "Traceback" not in err, err
    assert not out.exists()


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
