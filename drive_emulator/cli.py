"""``drive-emulator``: the three emulated drives as a process on a python-can bus.

Owns the command line (python-can's -i/-c/-b, ``--nodes``, ``--scenario``, ``--plant``,
``--period``, ``--duration``) and running the emulator until SIGINT/SIGTERM (or
``--duration`` seconds of wall time). Prints the nodes, the bus, the plant's hash and the bus
load of the drives' default PDO set at start-up. Every error a user can cause (arguments, the
scenario, the plant file, the bus): one line on stderr naming the culprit, exit code 2, no
traceback; all of them but a bus that dies while running are found before the bus is opened.

Layering: drive_emulator may use protocol and gimbal_rt.model; its command line
(drive_emulator/cli.py) may also import gimbal_rt.sim.scenario, the one reader of the scenario
format. This module reads ``--scenario`` with it (so the file means here what it means to
``gimbal-rt sim``) and takes into the :class:`EmulatorConfig` what concerns the drives: the
seed, the initial ``q``/``qd``, ``[sensors]``, the ``[[fault]]`` entries, ``[plant]`` (the
physics the drives simulate; ``--plant FILE`` over it, default the shipped parameters), and the
period (the scenario's cycle, ``gimbal_rt.sim.scenario.DT``). The rest of the file
(controller, planner, goals, set-points) is the controller's business: checked by the
reader, ignored here. The emulator library itself never imports gimbal_rt.sim.
"""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from types import FrameType
from typing import NoReturn

import can

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.model.params import default_params, load_params
from gimbal_rt.sim.scenario import DT, Scenario, load_scenario
from protocol.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus
from protocol.busload import bus_load, format_load, pdo_frame_rates
from protocol.eds import load_dictionary
from protocol.pdo import default_layouts

__all__ = ["main", "build_parser", "emulator_config", "config_from_scenario", "MAX_DURATION"]

#: Longest ``--duration`` (s of wall time, about 116 days). Beyond ~9e9 s the timer thread
#: overflows (threading.TIMEOUT_MAX) and the process would run forever; a run that long is a typo.
MAX_DURATION = 1e7
DEFAULT_PERIOD = 1e-3


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line on stderr (exit 2), like every other error of the command."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="drive-emulator",
        description="Emulated CiA-402 servodrives (node id = axis) with the gimbal's physics "
                    "behind them, on a python-can bus.")
    add_bus_arguments(p)
    p.add_argument("--nodes", type=int, nargs="+", default=[1, 2, 3], metavar="ID",
                   help="node ids (= axes) to emulate (default 1 2 3)")
    p.add_argument("--scenario", type=Path, default=None,
                   help="scenario TOML (the format of gimbal-rt sim): the drives take its seed, "
                        "[initial] q and qd, [sensors] and [[fault]] sensor faults, and run at "
                        "its period")
    p.add_argument("--plant", type=Path, default=None, metavar="FILE",
                   help="parameter file of the gimbal the drives simulate (format of "
                        "gimbal_rt/data/gimbal_params.toml, with friction; over the scenario's "
                        "[plant]; default: the shipped parameters)")
    p.add_argument("--period", type=float, default=None,
                   help=f"simulated seconds per SYNC (default {DEFAULT_PERIOD:g}; with "
                        "--scenario: the scenario's)")
    p.add_argument("--duration", type=float, default=None,
                   help=f"exit after this many seconds of wall time (at most {MAX_DURATION:g}; "
                        "default: run until stopped)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    return p


def emulator_config(scenario: Scenario, nodes: Sequence[int] = (1, 2, 3)) -> EmulatorConfig:
    """What ``scenario`` says about the drives' world, for the drives ``nodes``."""
    return EmulatorConfig(nodes=tuple(nodes), period=DT, q0=scenario.q0, qd0=scenario.qd0,
                          seed=scenario.seed, sensors=scenario.sensors,
                          faults=tuple(scenario.faults), params=scenario.plant)


def config_from_scenario(path: str | Path, nodes: Sequence[int] = (1, 2, 3)) -> EmulatorConfig:
    """Read the scenario at ``path`` (ScenarioError naming file and key) for the drives."""
    return emulator_config(load_scenario(path), nodes)


def _config(args: argparse.Namespace) -> EmulatorConfig:
    """The emulator's config from the arguments; ValueError naming the culprit."""
    if args.duration is not None and not 0.0 < args.duration <= MAX_DURATION:
        raise ValueError(f"--duration: must be in (0, {MAX_DURATION:g}] s, got {args.duration}")
    plant = load_params(args.plant) if args.plant is not None else None
    if args.scenario is None:
        period = DEFAULT_PERIOD if args.period is None else args.period
        return EmulatorConfig(nodes=tuple(args.nodes), period=period, params=plant)
    if args.period is not None and args.period != DT:
        raise ValueError(f"--period: the scenario {args.scenario} runs at {DT:g} s per SYNC, "
                         f"got {args.period:g} (leave --period out)")
    cfg = config_from_scenario(args.scenario, args.nodes)
    return cfg if plant is None else replace(cfg, params=plant)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        bus_cfg = bus_config_from_args(args)
        cfg = _config(args)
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
        plant = (cfg.params if cfg.params is not None else default_params()).hash
        print(f"drive-emulator: nodes {' '.join(map(str, cfg.nodes))} on {bus_cfg.interface} "
              f"{bus_cfg.resolved_channel!r}, {cfg.period * 1e3:g} ms per SYNC, seed {cfg.seed}, "
              f"{len(cfg.faults)} scenario sensor fault(s), plant {plant}", flush=True)
        print(format_load(load, "default PDO set bus load"), flush=True)
        if args.duration is not None:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True
            timer.start()
        # What exists now (the imports, the model, the dictionaries: ~55,000 objects) is never
        # scanned again, as the service's clock does for its own: a full collection of it took
        # 15-57 ms (measured), SYNCs unanswered meanwhile (the likely cause of a rare "node N:
        # 50 TPDO1 missing in a row" in the benchmarks); after the freeze one takes
        # microseconds. Hardware drives do not pause; neither should their stand-in.
        gc.collect()
        gc.freeze()
        t0 = time.monotonic()
        emu.serve(stop)
        print(f"drive-emulator: stopped after {time.monotonic() - t0:.1f} s, {emu.k} SYNCs, "
              f"{emu.frames_in} frames in, {emu.frames_out} out, "
              f"{emu.internal_errors} internal errors", flush=True)
        return 1 if emu.internal_errors else 0
    except (can.CanError, OSError) as exc:
        # The bus failed under the running drives (interface down, adapter unplugged).
        print(f"drive-emulator: error: bus {bus_cfg.interface} {bus_cfg.resolved_channel!r}: "
              f"{exc}", file=sys.stderr)
        return 2
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main())
