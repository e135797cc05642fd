"""deploy/install.sh: --dry-run says everything it would do and does nothing.

The script runs from a copy of deploy/ (so the tree is never touched) with every command that
could change the machine (install, useradd, systemctl, pip via python, ...) shadowed on PATH by
a stub that records its call: a dry run must leave that record empty.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MUTATING = ("install", "useradd", "groupadd", "systemctl", "systemd-tmpfiles", "python3",
            "pip", "cp", "mkdir", "chown", "chmod", "ln", "rm")


def _tree(tmp_path: Path) -> Path:
    """A copy of the repository's deploy/ (and pyproject.toml) to run the script from."""
    src = tmp_path / "src"
    shutil.copytree(ROOT / "deploy", src / "deploy")
    shutil.copy(ROOT / "pyproject.toml", src / "pyproject.toml")
    toml = src / "deploy" / "gimbal-rt.toml"
    if not toml.exists():  # SERVICE's file; the script refuses to run without it (tested below)
        toml.write_text("# placeholder for the test\n")
    return src


def _stubs(tmp_path: Path) -> tuple[Path, Path]:
    bindir, log = tmp_path / "stubs", tmp_path / "calls.log"
    bindir.mkdir()
    for name in MUTATING:
        p = bindir / name
        p.write_text(f'#!/bin/sh\necho "{name} $*" >> "{log}"\n')
        p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return bindir, log


def _run(script: Path, *args: str, path: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PATH=path, PYTHON="python3")
    return subprocess.run(["sh", str(script), *args], capture_output=True, text=True,
                          env=env, timeout=60)


@pytest.mark.skipif(shutil.which("getent") is None, reason="getent (libc-bin) not found")
def test_dry_run_prints_every_step_and_changes_nothing(tmp_path: Path) -> None:
    src = _tree(tmp_path)
    bindir, log = _stubs(tmp_path)
    r = _run(src / "deploy" / "install.sh", "--dry-run", "--bench",
             path=f"{bindir}:{os.environ['PATH']}")
    assert r.returncode == 0, r.stderr
    assert not log.exists(), f"a dry run ran: {log.read_text()}"
    out = r.stdout
    # the user (unless this machine has one already), the venv and the package
    assert "would run: useradd --system" in out or "exists: user gimbal" in out
    assert "would run: install -d -m 0755 /opt/gimbal-rt" in out
    assert f"-m pip install --quiet --upgrade {src}" in out
    # the default configuration, the zenoh configs and the units
    for dest in ("/etc/gimbal-rt/gimbal-rt.toml", "/etc/gimbal-rt/zenoh/service-local.json5",
                 "/etc/gimbal-rt/zenoh/service-remote.json5", "/etc/gimbal-rt/zenoh/router.json5",
                 "/etc/gimbal-rt/zenoh/operator-site.json5",
                 "/etc/systemd/system/gimbal-rt.service",
                 "/etc/systemd/system/drive-emulator.service",
                 "/etc/systemd/system/gimbal-vcan.service", "/etc/tmpfiles.d/gimbal-rt.conf"):
        assert dest in out, dest
    # no password ships: the site files are templates, and the script says how to fill them
    assert "gimbal-rt zenoh-credentials' (deploy/README.md)" in out
    if Path("/run/systemd/system").is_dir():
        assert "would run: systemctl enable gimbal-vcan.service drive-emulator.service" in out
        assert "would run: systemctl enable gimbal-rt.service" in out
    else:
        assert "systemd is not running here" in out


def test_refuses_bad_options_and_missing_files(tmp_path: Path) -> None:
    src = _tree(tmp_path)
    script = src / "deploy" / "install.sh"
    r = _run(script, "--frobnicate", path=os.environ["PATH"])
    assert r.returncode == 2 and "unknown option --frobnicate" in r.stderr
    (src / "deploy" / "gimbal-rt.toml").unlink()
    r = _run(script, "--dry-run", path=os.environ["PATH"])
    assert r.returncode == 2 and "gimbal-rt.toml is missing" in r.stderr
    assert r.stdout == ""  # checked before anything starts


def test_script_is_posix_sh_and_matches_units() -> None:
    script = ROOT / "deploy" / "install.sh"
    assert subprocess.run(["sh", "-n", str(script)], capture_output=True).returncode == 0
    text = script.read_text()
    assert "PREFIX=/opt/gimbal-rt" in text and "$PREFIX/.venv" in text
    for unit in ("gimbal-rt.service", "drive-emulator.service"):
        assert "ExecStart=/opt/gimbal-rt/.venv/bin/" in (ROOT / "deploy" / unit).read_text()
