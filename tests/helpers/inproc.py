"""The service's set-up in a child process of a test: a config on a virtual bus (nothing
real time, every stop limit out of the way: what these tests look at is the log, the helpers
and the shut-down) and the emulated drives serving that bus in a thread beside it."""

from __future__ import annotations

import os
import textwrap
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass
class Drives:
    """What :func:`drives_beside` gives: the loaded service config and the drives' stop."""

    cfg: Any  # gimbal_rt.service.config.ServiceConfig
    stop: threading.Event


@contextmanager
def drives_beside(work: Path, zport: int, gimbal: str, channel: str) -> Iterator[Drives]:
    """``work/svc.toml`` for gimbal ``gimbal`` (zenoh on ``zport``, logs in ``work/logs``,
    virtual bus ``channel``-<pid>), loaded; the drives (q0 = 0.1, -0.05, 0.2) served until the
    block ends."""
    import can

    from drive_emulator.emulator import DriveEmulator, EmulatorConfig
    from gimbal_rt.service.config import load_config

    cfg_path = work / "svc.toml"
    cfg_path.write_text(textwrap.dedent(f"""
        id = "{gimbal}"
        [bus]
        interface = "virtual"
        channel = "{channel}-{os.getpid()}"
        [zenoh]
        listen = ["tcp/127.0.0.1:{zport}"]
        [log]
        directory = "{work / 'logs'}"
        [realtime]
        priority = 0
        lock_memory = false
        [health]
        missed_tpdo = 1000
        overruns = 0
        heartbeat_factor = 100.0
        [fieldbus]
        sync_watchdog = false
    """))
    cfg = load_config(str(cfg_path))
    drive_bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
    emu = DriveEmulator(drive_bus, EmulatorConfig(q0=(0.1, -0.05, 0.2)))
    stop = threading.Event()
    t = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    t.start()
    try:
        yield Drives(cfg, stop)
    finally:
        stop.set()
        t.join(5)
        drive_bus.shutdown()
