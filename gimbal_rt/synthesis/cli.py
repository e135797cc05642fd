"""The ``gimbal-rt synth`` sub-command: model + spec -> verified gains file and pole table.

Owns only argument handling and exit codes; ``gimbal_rt/cli.py`` calls :func:`register`.
Exit codes: 0 designed and verified; 2 bad input or a spec that cannot be met, as one line on
stderr: ``gimbal-rt synth: error: FILE: key: what`` (a bad ``--params`` or ``--spec`` file,
an ``--out`` that cannot be written), ``gimbal-rt synth: error: infeasible: ...`` (naming the
design, link, vertex and constraint). Inputs and ``--out`` are checked before the synthesis
(seconds of LMI solving) starts.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["register", "run"]


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``synth`` to an ``argparse`` sub-parser set (``parser.add_subparsers()``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "synth", help="LMI synthesis of the controller and observer gains",
        description="Design the LPV I-PD controllers and observers (thesis 3.3, 5.2-5.3) by LMIs "
                    "(cvxpy + Clarabel), verify them in continuous and discrete time, print the "
                    "achieved pole regions per link and vertex, and write the gains file.")
    p.add_argument("--params", metavar="FILE", help="model parameter file (default: shipped)")
    p.add_argument("--spec", metavar="FILE",
                   help="design spec TOML: [controller.link2] settling_time = 2.0, cone_deg = "
                        "5.0, max_pole_speed = 1500.0; also observer_full, observer_position "
                        "(default: the thesis' targets)")
    p.add_argument("--out", metavar="FILE",
                   help="write the gains here (e.g. gains.toml); without it nothing is written")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from gimbal_rt.cliutil import check_writable
    from gimbal_rt.model import ParamsError, load_params
    from gimbal_rt.synthesis.design import synthesize
    from gimbal_rt.synthesis.gains import save_gains
    from gimbal_rt.synthesis.lmi import SynthesisError
    from gimbal_rt.synthesis.report import format_report
    from gimbal_rt.synthesis.spec import SpecError, load_spec

    try:
        params = load_params(args.params) if args.params else None
        spec = load_spec(args.spec) if args.spec else None
        if args.out:
            check_writable(args.out, "--out")
    except (ParamsError, SpecError) as exc:
        path = args.params if isinstance(exc, ParamsError) else args.spec
        return _fail(_in_file(str(path), str(exc)))
    except ValueError as exc:
        return _fail(str(exc))
    try:
        gains = synthesize(params, spec)
    except SynthesisError as exc:
        return _fail(f"infeasible: {exc}")
    if not args.quiet:
        print(format_report(gains))
    if args.out:
        try:
            save_gains(gains, args.out)
        except OSError as exc:
            return _fail(f"--out {args.out}: cannot write ({exc.strerror or exc})")
        if not args.quiet:
            print(f"\nwrote {args.out}")
    elif not args.quiet:
        print("\n(no gains file written: use --out FILE)")
    return 0


def _in_file(path: str, msg: str) -> str:
    """``msg`` as ``FILE: key: what``: the file name first, once."""
    return msg if msg.startswith(f"{path}:") else f"{path}: {msg}"


def _fail(msg: str) -> int:
    one_line = "; ".join(line.strip() for line in msg.splitlines() if line.strip())
    print(f"gimbal-rt synth: error: {one_line}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m gimbal_rt.synthesis.cli``), same as ``gimbal-rt synth``."""
    parser = argparse.ArgumentParser(prog="gimbal-rt")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["synth", *(sys.argv[1:] if argv is None else argv)])
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
