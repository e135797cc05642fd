"""``drive-emulator``: the three emulated drives as a process on a python-can bus.

Owns the command line (python-can's -i/-c/-b, ``--nodes``, ``--scenario``, ``--period``) and
running the emulator until SIGINT/SIGTERM (or ``--duration`` seconds of wall time). Prints the
nodes, the bus and the bus load of the drives' default PDO set at start-up. Errors in the
arguments or the scenario: one line naming what was wrong, exit code 2, nothing started.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.scenario import config_from_scenario
from protocol.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus
from protocol.busload import bus_load, format_load, pdo_frame_rates
from protocol.eds import load_dictionary
from protocol.pdo import default_layouts

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="drive-emulator",
        description="Emulated CiA-402 servodrives (node id = axis) with the gimbal's physics "
                    "behind them, on a python-can bus.")
    add_bus_arguments(p)
    p.add_argument("--nodes", type=int, nargs="+", default=[1, 2, 3], metavar="ID",
                   help="node ids (= axes) to emulate (default 1 2 3)")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario TOML: seed, [initial] q and [[fault]] sensor faults")
    p.add_argument("--period", type=float, default=1e-3,
                   help="simulated seconds per SYNC (default 0.001)")
    p.add_argument("--duration", type=float, default=None,
                   help="exit after this many seconds of wall time (default: run until stopped)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        bus_cfg = bus_config_from_args(args)
        cfg = EmulatorConfig(nodes=tuple(args.nodes), period=args.period)
        if args.scenario is not None:
            cfg = config_from_scenario(args.scenario, cfg)
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration must be > 0 s, got {args.duration}")
        bus = open_bus(bus_cfg)
    except (ValueError, BusError) as exc:
        print(f"drive-emulator: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        emu = DriveEmulator(bus, cfg)
        layouts = default_layouts(load_dictionary(cfg.nodes[0]))
        load = bus_load(pdo_frame_rates(layouts, len(cfg.nodes), cfg.period, heartbeat_ms=100),
                        bus_cfg.bitrate)
        print(f"drive-emulator: nodes {' '.join(map(str, cfg.nodes))} on {bus_cfg.interface} "
              f"{bus_cfg.resolved_channel!r}, {cfg.period * 1e3:g} ms per SYNC, seed {cfg.seed}, "
              f"{len(cfg.faults)} scenario sensor fault(s)", flush=True)
        print(format_load(load, "default PDO set bus load"), flush=True)
        if args.duration is not None:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True
            timer.start()
        t0 = time.monotonic()
        emu.serve(stop)
        print(f"drive-emulator: stopped after {time.monotonic() - t0:.1f} s, {emu.k} SYNCs, "
              f"{emu.frames_in} frames in, {emu.frames_out} out, "
              f"{emu.internal_errors} internal errors", flush=True)
        return 1 if emu.internal_errors else 0
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
