"""``gimbal-rt sim SCENARIO.toml``: run a scenario and print its summary (docs/design.md CLI).

Owns the ``sim`` sub-command: the loop of :mod:`gimbal_rt.sim.runner` on the busless model
(``--bus none``), on the emulated drives behind the fieldbus master on an in-process python-can
virtual bus (``--bus embedded``, the default), or on a real bus (``-i/-c``). Must not hold
simulation logic.

Everything a user can get wrong is checked before the bus is opened and the run starts: the
options, that ``--summary`` can be written, the scenario, the ``--plant`` file (the simulated
gimbal, over the scenario's ``[plant]``), the controller's model and gains (``--params``, the
model, default the shipped parameters; ``--gains`` over the scenario's ``[controller] gains``
over the shipped gains for that model; decided here once and handed down), and that the
run's per-cycle record fits in the memory available.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from gimbal_rt.cliutil import add_bus_options

if TYPE_CHECKING:
    from gimbal_rt.model import GimbalParams
    from gimbal_rt.sim.scenario import Scenario
    from gimbal_rt.synthesis.gains import Gains

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="run a scenario (emulated drives + controller + planner), print its summary",
        description="Run SCENARIO.toml in lockstep (as fast as the CPU allows) and print the "
                    "summary. --bus none closes the loop on the model directly.")
    p.add_argument("scenario", help="scenario file (TOML, see docs/design.md)")
    add_bus_options(p)
    p.add_argument("--out", help="also write every cycle of the run as MCAP to this file "
                                 "(gimbal-rt replay / report read it), on every --bus")
    p.add_argument("--summary", help="also write the summary as JSON to this file")
    p.add_argument("--plant", metavar="FILE",
                   help="parameter file of the simulated gimbal (format of "
                        "gimbal_rt/data/gimbal_params.toml, with friction; over the scenario's "
                        "[plant]); the controller's model is --params. Not with "
                        "--bus external (there: drive-emulator --plant)")
    p.add_argument("--params", metavar="FILE",
                   help="the controller's model: a parameter file (same format) for the "
                        "feed-forward, the gain schedule, the FTC observers and the log; "
                        "default the shipped parameters, whatever the plant")
    p.add_argument("--gains", metavar="FILE",
                   help="gains file computed for that model (gimbal-rt synth --params); over "
                        "the scenario's [controller] gains; default the shipped gains if "
                        "computed for the model, else designed for it (seconds)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the cycles to the wall clock instead of lockstep")
    p.set_defaults(func=run)


def _available_memory() -> int:
    """Bytes of memory available to a new allocation (MemAvailable; else the free pages)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))


def _check_memory(scenario: Scenario) -> None:
    """Refuse a run whose per-cycle record cannot be held: found now, not as an out-of-memory
    kill halfway through (the record is allocated lazily, one page at a time)."""
    from gimbal_rt.sim.record import NCOL

    need = scenario.cycles * NCOL * 8
    have = _available_memory()
    if need > have:
        raise ValueError(f"{scenario.source}: duration: {scenario.duration:g} s needs a "
                         f"{need / 1e9:.1f} GB per-cycle record, more than the "
                         f"{have / 1e9:.1f} GB of memory available")


def _load_model(path: str | None) -> GimbalParams:
    """The controller's model: ``--params`` loaded now, else the shipped parameters."""
    from gimbal_rt.model import default_params
    from gimbal_rt.model.params import load_params

    if path is None:
        return default_params()
    try:
        return load_params(path)
    except ValueError as exc:
        raise ValueError(f"--params: {exc}") from None


def _load_gains(scenario: Scenario, path: str | None, params: GimbalParams) -> Gains:
    """The controller's gains for ``params``: ``--gains`` over the scenario's gains file over
    the shipped gains (designed for ``params`` if they were not computed for it)."""
    from gimbal_rt.synthesis.gains import default_gains, load_gains

    if path is not None:
        try:
            return load_gains(path, params)
        except ValueError as exc:
            msg = str(exc)
            raise ValueError(f"--gains: {msg if msg.startswith(path) else f'{path}: {msg}'}"
                             ) from None
    sp = scenario.gains_file
    if sp is None:
        return default_gains(params)
    try:
        return load_gains(sp, params)
    except ValueError as exc:
        msg = str(exc)
        if not msg.startswith(str(sp)):
            msg = f"{sp}: {msg}"
        raise ValueError(f"{scenario.source}: controller.gains: {msg}") from None


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.cliutil import check_writable
    from gimbal_rt.sim.runner import run_scenario
    from gimbal_rt.sim.scenario import load_scenario, with_plant
    from gimbal_rt.sim.summary import format_summary, json_default

    bus_given = args.interface is not None or args.channel is not None
    if args.bus == "none" and bus_given:
        raise ValueError("-i/-c: give either --bus none or a bus (-i/-c), not both")
    if args.plant is not None and args.bus == "external":
        raise ValueError("--plant: not with --bus external: the drives there simulate their own "
                         "plant (give it to drive-emulator --plant)")
    if args.out is not None:  # every cycle to MCAP (gimbal_rt.log), same arguments
        from functools import partial

        from gimbal_rt.log.simlog import check_out, run_scenario_logged

        run_scenario = partial(run_scenario_logged, out=check_out(args.out),  # noqa: F811
                               params_path=args.params)
    if args.summary is not None:
        check_writable(args.summary, "--summary")
    scenario = with_plant(load_scenario(args.scenario), args.plant)
    params = _load_model(args.params)
    gains = _load_gains(scenario, args.gains, params)
    _check_memory(scenario)
    if args.bus == "external" and args.interface is None:
        raise ValueError("--bus external: give the bus the drives are on (-i IFACE -c CHAN)")
    # one entry for every bus (gimbal_rt.sim.runner.sim_hardware); -i/-c alone: embedded there
    result = run_scenario(scenario, bus=args.bus, interface=args.interface,
                          channel=args.channel, bitrate=args.bitrate, report=True,
                          realtime=bool(args.realtime), gains=gains, params=params)
    print(format_summary(result.summary))
    if args.summary is not None:
        Path(args.summary).write_text(json.dumps(result.summary, indent=2,
                                                 default=json_default) + "\n")
        print(f"summary written to {args.summary}", file=sys.stderr)
    return 0
