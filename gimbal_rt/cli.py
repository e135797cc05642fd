"""The ``gimbal-rt`` command line: one sub-command per job, each registered by its own module.

Owns argument dispatch only: every sub-command lives with the code it drives and exposes
``register(subparsers)``, which adds its parser with ``set_defaults(func=run)``. Must not hold
any logic of its own beyond turning a known error into a message and an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Modules that register sub-commands, in the order they appear in --help.
COMMAND_MODULES = (
    "gimbal_rt.synthesis.cli",
    "gimbal_rt.sim.cli",
    "gimbal_rt.model.openloop",
    "gimbal_rt.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gimbal-rt",
        description="Real-time CiA-402 control of a 3-axis camera gimbal (LPV I-PD + sensor FTC).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue  # that part of the service is not built yet
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError) as exc:
        # Known, user-caused failures (bad files, bad values): one clear line, no traceback.
        print(f"gimbal-rt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
