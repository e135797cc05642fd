"""Defaults that run: the shipped configuration (deploy/gimbal-rt.toml) as the product ships
it. ``deploy/try-service.sh`` (the emulated drives, the service with deploy/try-service.toml
and a command, in one private network namespace, ``unshare -rn``) holds without a fault,
answers ``status`` and cleans up;
its bad usage is one line and exit 2; the shipped SYNC watchdog reaches the drives' 0x2031;
``run --log-dir`` overrides the config's folder and is refused cleanly when bad.

Not here: the issue's run of the shipped limits beside a CPU burner. On this 2-CPU VM the
emulated drives (a Python process on python-can's udp_multicast, 0.7-1 ms of CPU per SYNC)
and a burner leave the service too little CPU to hold 1 kHz without real-time priority: it
quick-stopped within 0.6-3.7 s of holding in every arrangement tried (everything in
``unshare -rn``; the drives at SCHED_FIFO 70 as root with the service's CAP_SYS_NICE
dropped; skipped cycles counted instead of stopping), on skipped cycles or on TPDO1s answered
a SYNC late. The tests that run the service end to end (tests/test_service_e2e.py and
others) use tests/helpers/netns.relaxed_service_toml's limits, the rig's floor.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from helpers.netns import needs_msgpack, needs_unshare

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "deploy" / "gimbal-rt.toml"


@needs_unshare
@needs_msgpack
def test_try_service_runs_a_command_in_its_namespace(tmp_path: Path) -> None:
    """deploy/try-service.sh with a command instead of the shell: the status answered from
    inside the namespace, then the service stopped (SIGTERM) and its log written."""
    logs = tmp_path / "logs"
    r = subprocess.run([str(ROOT / "deploy" / "try-service.sh"), "--log-dir", str(logs),
                        "--", "gimbal-rt", "status"], capture_output=True, text=True,
                       timeout=400, cwd=tmp_path)
    why = r.stdout[-3000:] + r.stderr[-2000:]
    assert r.returncode == 0, why
    m = re.search(r"namespace PID (\d+) \(join it: nsenter -t \1 -U -n", r.stdout)
    assert m is not None, why
    status = json.loads(r.stdout[r.stdout.index("\n{") + 1:])
    assert status["ok"] is True and status["gimbal"] == "g1", why
    # what a user trying the README gets: the gimbal up and holding, no stop
    assert status["state"] in ("holding", "moving") and status["faults"] == [], why
    out = (logs / "try-service.out").read_text()
    assert "stopping (SIGTERM)" in out, out[-3000:]  # cleaned up by the script's exit
    assert list(logs.glob("gimbal-g1-*.mcap")), out[-3000:]
    assert not Path(f"/proc/{m.group(1)}").exists(), why  # the namespace's process is gone


def test_the_shipped_sync_watchdog_reaches_the_drives() -> None:
    """``fieldbus.sync_watchdog_periods`` of the shipped file written to every drive's 0x2031
    (tenths of the period, the EDS's unit), not left at the drive's 1.5 periods."""
    from drive_emulator.emulator import DriveEmulator
    from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig
    from gimbal_rt.service.config import load_config

    from helpers.bus import virtual_bus

    periods = tomllib.loads(SHIPPED.read_text())["fieldbus"]["sync_watchdog_periods"]
    cfg = load_config(SHIPPED)
    drives_bus, master_bus = virtual_bus("defaults-swd"), virtual_bus("defaults-swd")
    emu = DriveEmulator(drives_bus)
    master = Cia402Master(MasterConfig(cycle=cfg.fieldbus.period,
                                       sync_watchdog_periods=cfg.fieldbus.sync_watchdog_periods),
                          bus=master_bus, pump=emu.poll, report=None)
    try:
        master.start(enable=False)
        shown = [master.sdo_read(node, 0x2031, 0) for node in (1, 2, 3)]
    finally:
        master_bus.shutdown()
        drives_bus.shutdown()
    assert shown == [round(periods * 10)] * 3, shown


def test_run_log_dir_overrides_the_configs_folder(tmp_path: Path) -> None:
    """``run --log-dir`` replaces ``[log] directory`` (the shipped /var/log/gimbal-rt): a
    folder that cannot be made is refused naming it, one line, exit 2, before anything opens."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "run", "--config", str(SHIPPED),
                        "--log-dir", str(blocker / "logs")], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"log.directory {blocker / 'logs'}: cannot create" in lines[0], r
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "run", "--log-dir", ""],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2, r
    assert r.stderr.strip().endswith("--log-dir: expected a folder, got ''"), r.stderr


def test_try_service_refuses_bad_usage(tmp_path: Path) -> None:
    r = subprocess.run([str(ROOT / "deploy" / "try-service.sh"), "--bogus"],
                       capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == "", r
    assert r.stderr == "try-service.sh: unknown argument '--bogus' (see --help)\n", r.stderr


def test_the_try_config_differs_from_the_built_in_defaults_only_in_the_rigs_limits() -> None:
    """deploy/try-service.toml is the built-in defaults but the bus and the limits its header
    explains (a try on the emulator is the product, not another configuration of it)."""
    from dataclasses import replace

    from gimbal_rt.service.config import load_config

    tried, built_in = load_config(ROOT / "deploy" / "try-service.toml"), load_config(None)
    assert tried.health.missed_tpdo == 80 and tried.health.overruns is None
    assert not tried.fieldbus.sync_watchdog and tried.bus.interface == "udp_multicast"
    same = replace(tried, source=built_in.source, bus=built_in.bus, health=built_in.health,
                   fieldbus=built_in.fieldbus)
    assert same == built_in
