"""Runs inside a private network namespace (``unshare -rn``: loopback only), where python-can's
udp_multicast may be used: the loopback set-up, the skip markers, the runner."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]

# loopback up, with multicast routed over it (the only interface in the namespace)
LO_MULTICAST = ("ip link set lo up; ip link set lo multicast on; "
                "ip route add 224.0.0.0/4 dev lo")


def unshare_works() -> bool:
    if shutil.which("unshare") is None:
        return False
    try:
        return subprocess.run(["unshare", "-rn", "true"], timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


needs_unshare = pytest.mark.skipif(not unshare_works(),
                                   reason="unshare -rn does not work on this machine")
needs_msgpack = pytest.mark.skipif(
    importlib.util.find_spec("msgpack") is None,
    reason="python-can's udp_multicast needs msgpack (python-can[multicast])")


def run_in_netns(script: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """``sh -c script`` in a new user + network namespace, from the repository root."""
    return subprocess.run(["unshare", "-rn", "sh", "-c", script], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def run_driver_in_netns(driver: str, out: Path,
                        timeout: float = 120) -> tuple[subprocess.CompletedProcess[str], str]:
    """``python driver out`` in the namespace (multicast loopback up); the run and the text of
    ``processes.log`` beside ``out`` (empty if the driver wrote none)."""
    r = run_in_netns(f"set -e; {LO_MULTICAST}; {sys.executable} {driver} {out}", timeout)
    log = out.parent / "processes.log"
    return r, log.read_text() if log.exists() else ""


def driver_result(driver: str, out: Path, timeout: float = 120,
                  keep: int = 4000) -> tuple[dict[str, Any], str]:
    """:func:`run_driver_in_netns`, asserted to have ended well and written ``out``: the
    driver's JSON result and a text to explain a failed assert (the result's head, the
    processes' log's tail)."""
    r, logs = run_driver_in_netns(driver, out, timeout=timeout)
    assert r.returncode == 0 and out.exists(), r.stderr + logs[-keep:]
    res: dict[str, Any] = json.loads(out.read_text())
    return res, json.dumps(res, indent=1)[:keep] + "\n" + logs[-3000:]


def relaxed_service_toml(gimbal_id: str, port: int, logs: Path, extra: str = "") -> str:
    """The service config of the end-to-end tests on udp_multicast in a user namespace, with
    the health limits relaxed to this rig's floor: no SCHED_FIFO there, and the emulated
    drives (python-can's udp_multicast, 0.7-1 ms of CPU per SYNC here) share the VM's two CPUs
    with the service, so the drives' answers come late and whole runs of cycles are skipped
    (lateness p50 0.2-1 ms, 20-cycle runs of stalls within a second of holding, measured with
    the shipped limits). Only the emulator's death may stop the gimbal (80 TPDO1 missing in a
    row: a TPDO1 answering an earlier SYNC counts as missing, gimbal_rt.fieldbus.master);
    skipped cycles are counted, never a stop; the drives' SYNC watchdog off. What the
    shipped limits (deploy/gimbal-rt.toml) do is tested where a test sets them: the stall
    rule in tests/test_cycle.py, the TPDO1 one in tests/test_master_health.py, the watchdog's
    reaching the drives in tests/test_defaults_run.py. ``extra``: more TOML, appended."""
    return textwrap.dedent(f"""
        id = "{gimbal_id}"
        [bus]
        interface = "udp_multicast"
        [zenoh]
        listen = ["tcp/127.0.0.1:{port}"]
        [log]
        directory = "{logs}"
        [realtime]
        priority = 80
        cpu = "last"
        [health]
        missed_tpdo = 80
        overruns = 0
        [fieldbus]
        sync_watchdog = false
    """) + textwrap.dedent(extra)
