"""Runs inside a private network namespace (``unshare -rn``: loopback only), where python-can's
udp_multicast may be used: the loopback set-up, the skip markers, the runner."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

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
