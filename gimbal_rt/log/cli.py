"""``gimbal-rt replay``, ``gimbal-rt report``, ``gimbal-rt log recover|export``.

Owns the sub-commands over MCAP logs (arguments, checks before anything long starts, what is
printed, exit codes); the work is in gimbal_rt.log.replay / report / recover / export. Bad
input: one line on stderr naming the culprit, exit 2. Must not hold the logic itself.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run_replay", "run_report", "run_log"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay", help="re-run the controller on a log's inputs (--verify: bit for bit)",
        description="Rebuild the cycle from the log's metadata and feed it the logged measured "
                    "inputs, goals and commands. --verify: exit 1 at the first cycle whose "
                    "outputs differ from the log. --gains/--out: what other gains would have "
                    "commanded on the same data.")
    p.add_argument("log", help="run.mcap")
    p.add_argument("--verify", action="store_true", help="compare every cycle bit for bit")
    p.add_argument("--gains", help="other gains file (what-if)")
    p.add_argument("--out", help="write the replayed cycles as MCAP")
    p.set_defaults(func=run_replay)

    p = subparsers.add_parser(
        "report", help="one static HTML page from a log (plots, events, summary)",
        description="Tracking per axis, torques against limits, pointing error, fault "
                    "estimates against the injected faults, timing histograms, events and "
                    "a summary, in DIR/index.html (no network needed).")
    p.add_argument("log", help="run.mcap")
    p.add_argument("--out", default=None, help="output folder (default: LOG without .mcap "
                                               "+ '-report')")
    p.set_defaults(func=run_report)

    p = subparsers.add_parser("log", help="MCAP log tools: recover, export",
                              description="Tools for gimbal_rt MCAP logs.")
    sub = p.add_subparsers(dest="log_command", metavar="TOOL", required=True)
    r = sub.add_parser("recover", help="salvage a file cut short (no footer)",
                       description="Copy every complete chunk of a file cut short by a crash "
                                   "into a finished MCAP file.")
    r.add_argument("cut", help="CUT.mcap")
    r.add_argument("-o", "--out", help="FIXED.mcap (default: CUT-recovered.mcap)")
    r.set_defaults(func=run_log)
    e = sub.add_parser("export", help="bus frames for CAN tools (.log, .asc, .blf)",
                       description="Write the /can/frames of a log with python-can's writers.")
    e.add_argument("log", help="run.mcap")
    e.add_argument("--can", required=True, help="out.log (candump -L), out.asc or out.blf")
    e.add_argument("--channel", default="can0", help="channel name written (default can0)")
    e.set_defaults(func=run_log)


def _need_file(path: str, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} {path}: no such file")
    return p


def run_replay(args: argparse.Namespace) -> int:
    from gimbal_rt.log.reader import read_log
    from gimbal_rt.log.replay import ReplayMismatch, replay

    _need_file(args.log, "log")
    if args.gains is not None:
        _need_file(args.gains, "--gains")
    if args.gains is not None and args.verify:
        raise ValueError("--verify compares with the log's own gains: not with --gains")
    if args.out is not None and not args.out.endswith(".mcap"):
        raise ValueError(f"--out {args.out}: expected a file ending in .mcap")
    if not args.verify and args.out is None:
        raise ValueError("give --verify, or --out FILE (with or without --gains)")
    log = read_log(args.log, frames=False)
    try:
        res = replay(args.log, verify=args.verify, gains_path=args.gains, out=args.out,
                     log=log)
    except ReplayMismatch as exc:
        print(f"replay {args.log}: DIFFERS at {exc}", file=sys.stderr)
        return 1
    if args.verify:
        print(f"replay {args.log}: {res.cycles} cycles identical to the log, bit for bit "
              "(wall-clock fields aside)")
    if res.note is not None:
        print(f"replay {args.log}: {res.note}")
    for f in res.files:
        print(f"replayed cycles written to {f}")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from gimbal_rt.log.report import write_report

    p = _need_file(args.log, "log")
    out = Path(args.out) if args.out else p.with_name(p.stem + "-report")
    page = write_report(p, out)
    print(f"report: {page.resolve()}")
    return 0


def run_log(args: argparse.Namespace) -> int:
    if args.log_command == "recover":
        from gimbal_rt.log.recover import recover

        src = _need_file(args.cut, "log")
        dst = Path(args.out) if args.out else src.with_name(src.stem + "-recovered.mcap")
        res = recover(src, dst)
        state = "the file was complete" if res.complete else f"stopped at: {res.stopped_by}"
        print(f"recovered {res.messages} messages in {res.chunks} chunks, {res.seconds:.3f} s "
              f"of log time ({state}) -> {dst}")
        return 0
    from gimbal_rt.log.export import export_can

    _need_file(args.log, "log")
    n = export_can(args.log, args.can, args.channel)
    print(f"{n} frames written to {args.can}")
    return 0
