"""The systemd units in deploy/: `systemd-analyze verify` clean, gimbal-rt.service hardened to an
exposure <= 3.0 by `systemd-analyze security --offline=yes` while SCHED_FIFO stays permitted.

The judge is systemd's own analyser (a tool nobody here wrote). `verify` also checks that every
ExecStart= binary exists and is executable; the venv /opt/gimbal-rt/.venv that deploy/install.sh
creates is not on a build machine, so each unit is verified as a copy whose only change is the
/opt/gimbal-rt/ prefix, pointed at stub executables under tmp_path. Units whose commands are
system binaries (/bin/sh, /sbin/ip) are checked against the real ones.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNITS = sorted(p.name for p in DEPLOY.glob("*.service"))
PREFIX = "/opt/gimbal-rt/"
# the brief's bar; the unit measured 1.6 on systemd 252 (a bare unit: 9.6, measured below)
MAX_EXPOSURE = 3.0

ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(
    ANALYZE is None,
    reason="systemd-analyze not found (Debian package 'systemd'): units cannot be verified here")


def _stage(tmp_path: Path, name: str, text: str | None = None) -> Path:
    """Copy unit ``name`` into tmp_path with /opt/gimbal-rt/ moved under tmp_path (stubs made)."""
    text = (DEPLOY / name).read_text() if text is None else text
    root = tmp_path / "root"
    for m in re.finditer(r"^Exec\w+=[-@:+!]*(" + re.escape(PREFIX) + r"\S+)", text, re.M):
        stub = root / m.group(1).lstrip("/")
        stub.parent.mkdir(parents=True, exist_ok=True)
        stub.write_text("#!/bin/sh\n")
        stub.chmod(0o755)
    out = tmp_path / "units" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text.replace(PREFIX, f"{root}/{PREFIX.lstrip('/')}"))
    return out


def _analyze(*args: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60)


def _exposure(unit: Path) -> float:
    r = _analyze("security", "--offline=yes", str(unit))
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout + r.stderr)
    assert m, f"no exposure figure in:\n{r.stdout}\n{r.stderr}"
    return float(m.group(1))


def test_every_unit_is_shipped() -> None:
    assert {"gimbal-rt.service", "drive-emulator.service", "gimbal-vcan.service"} <= set(UNITS)


@pytest.mark.parametrize("name", UNITS)
def test_unit_verifies(tmp_path: Path, name: str) -> None:
    for other in UNITS:  # Requires=/After= partners must be found beside it
        unit = _stage(tmp_path, other)
    unit = tmp_path / "units" / name
    r = _analyze("verify", str(unit))
    assert r.returncode == 0 and name not in r.stderr, f"{name}:\n{r.stdout}\n{r.stderr}"


def test_gimbal_rt_exposure_and_realtime_permitted(tmp_path: Path) -> None:
    unit = _stage(tmp_path, "gimbal-rt.service")
    exposure = _exposure(unit)
    assert exposure <= MAX_EXPOSURE, f"exposure {exposure} > {MAX_EXPOSURE}"

    # reference: the same ExecStart with no hardening at all scores about 9.6
    bare = _stage(tmp_path / "bare", "gimbal-rt.service",
                  "[Service]\nExecStart=/opt/gimbal-rt/.venv/bin/gimbal-rt run\n")
    assert _exposure(bare) >= 9.0

    # SCHED_FIFO and mlockall stay possible: systemd's own per-setting verdicts
    r = _analyze("security", "--offline=yes", "--json=short", str(unit))
    checks = {c["name"]: c for c in json.loads(r.stdout)}
    assert checks["RestrictRealtime="]["set"] is False, "RestrictRealtime= forbids SCHED_FIFO"
    assert checks["SystemCallFilter=~@resources"]["set"] is False, \
        "sched_setscheduler/sched_setaffinity (@resources) must stay allowed"
    assert checks["User=/DynamicUser="]["set"] is True, "must not run as root"
    service_set = _analyze("syscall-filter", "@system-service").stdout.split()
    for group, calls in (("@resources", ("sched_setscheduler", "sched_setaffinity")),
                         ("@memlock", ("mlockall",))):
        assert group in service_set, f"{group} not in @system-service"
        listed = _analyze("syscall-filter", group).stdout.split()
        assert all(c in listed for c in calls), f"{calls} not in {group}"

    text = (DEPLOY / "gimbal-rt.service").read_text()
    settings = dict(re.findall(r"^(\w+)=(.*)$", text, re.M))
    assert settings["Type"] == "notify" and "WatchdogSec" in settings
    assert settings["Restart"] == "on-failure"
    assert int(settings["LimitRTPRIO"]) >= 80, "the cycle thread's FIFO priority needs room"
    assert settings["LimitMEMLOCK"] == "infinity"
    assert settings["CapabilityBoundingSet"] == "", "FIFO via LimitRTPRIO needs no capability"
    assert "RestrictRealtime" not in settings
    assert settings["User"] == "gimbal" and settings["NoNewPrivileges"] == "yes"
    assert set(settings["RestrictAddressFamilies"].split()) == {
        "AF_CAN", "AF_INET", "AF_INET6", "AF_UNIX", "AF_NETLINK"}
    assert settings["LogsDirectory"] == "gimbal-rt"
    assert settings["ExecStart"].startswith("/opt/gimbal-rt/.venv/bin/gimbal-rt run ")


def test_gimbal_rt_stop_signals_the_main_process_only(tmp_path: Path) -> None:
    """KillMode=mixed: systemd's SIGTERM reaches the service only, which ends its MCAP writer
    after the last record (tests/test_log_survival.py); what is left then gets SIGKILL.
    systemd-analyze verify takes the setting, and names a kill mode it cannot parse (the
    control: the same unit with a bad value)."""
    text = (DEPLOY / "gimbal-rt.service").read_text()
    settings = dict(re.findall(r"^(\w+)=(.*)$", text, re.M))
    assert settings["KillMode"] == "mixed" and settings["KillSignal"] == "SIGTERM"
    assert "SendSIGKILL" not in settings, "what is left after TimeoutStopSec must be killed"
    for other in UNITS:
        _stage(tmp_path, other)
    r = _analyze("verify", str(tmp_path / "units" / "gimbal-rt.service"))
    assert r.returncode == 0 and "kill mode" not in r.stderr.lower(), r.stderr
    bad = _stage(tmp_path / "bad", "gimbal-rt.service",
                 text.replace("KillMode=mixed", "KillMode=main-only"))
    r = _analyze("verify", str(bad))
    assert "Failed to parse kill mode" in r.stderr, r.stderr
