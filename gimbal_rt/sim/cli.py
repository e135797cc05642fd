"""``gimbal-rt sim SCENARIO.toml``: run a scenario and print its summary (DESIGN.md CLI).

Owns the ``sim`` sub-command: the loop of :mod:`gimbal_rt.sim.runner` on the busless model
(``--bus none``), on the emulated drives behind the fieldbus master on an in-process python-can
virtual bus (``--bus embedded``, the default), or on a real bus (``-i/-c``). Must not hold
simulation logic.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="run a scenario (emulated drives + controller + planner), print its summary",
        description="Run SCENARIO.toml in lockstep (as fast as the CPU allows) and print the "
                    "summary. --bus none closes the loop on the model directly.")
    p.add_argument("scenario", help="scenario file (TOML, see DESIGN.md)")
    p.add_argument("--bus", choices=("none", "embedded"), default="embedded",
                   help="none: no fieldbus; embedded (default): drives in-process on a "
                        "python-can virtual bus")
    p.add_argument("-i", "--interface", help="python-can interface (drives on a real bus)")
    p.add_argument("-c", "--channel", help="python-can channel")
    p.add_argument("-b", "--bitrate", type=int, help="bit rate")
    p.add_argument("--out", help="write the run as MCAP")
    p.add_argument("--summary", help="also write the summary as JSON to this file")
    p.add_argument("--realtime", action="store_true",
                   help="pace the cycles to the wall clock instead of lockstep")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.sim.runner import run_scenario
    from gimbal_rt.sim.scenario import load_scenario
    from gimbal_rt.sim.summary import _json_default, format_summary

    bus_given = args.interface is not None or args.channel is not None
    if args.bus == "none" and bus_given:
        raise ValueError("-i/-c: give either --bus none or a bus (-i/-c), not both")
    if args.out is not None:
        # The MCAP writer plugs into SimRunner(hook=...) once it exists.
        raise ValueError("--out: MCAP logging is not yet available in this build")
    scenario = load_scenario(args.scenario)
    result = run_scenario(scenario, bus=args.bus != "none" or bus_given,
                          interface=args.interface or "virtual", channel=args.channel,
                          bitrate=args.bitrate, report=True, realtime=bool(args.realtime))
    print(format_summary(result.summary))
    if args.summary is not None:
        Path(args.summary).write_text(json.dumps(result.summary, indent=2,
                                                 default=_json_default) + "\n")
        print(f"summary written to {args.summary}", file=sys.stderr)
    return 0
