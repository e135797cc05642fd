"""The ``gimbal-rt`` command line: one sub-command per job, each registered by its own module.

Owns argument dispatch only: every sub-command lives with the code it drives and exposes
``register(subparsers)``, which adds its parser with ``set_defaults(func=run)``. Must not hold
any logic of its own beyond turning a known error into a message and an exit code.

Errors a user can cause (bad files and values: ``ValueError`` and the project's errors derived
from it; ``OSError``; ``MemoryError``; the bus: ``can.CanError``; the drives:
``gimbal_rt.fieldbus.master.MasterError``) end as ONE line on stderr,
``gimbal-rt COMMAND: error: CULPRIT: what``, and exit code 2, never a traceback; usage errors
too (:class:`OneLineParser`). Anything else is a bug and keeps its traceback; so does every
error with ``GIMBAL_RT_TRACEBACK=1`` in the environment (a ValueError can be a bug too).
Sub-commands check what they can before anything long starts
(gimbal_rt.cliutil.check_writable is their check of an output file); none imports this module.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

# Modules that register sub-commands, in the order they appear in --help.
COMMAND_MODULES = (
    "gimbal_rt.synthesis.cli",
    "gimbal_rt.sim.cli",
    "gimbal_rt.model.openloop",
    "gimbal_rt.model.family",
    "gimbal_rt.identify.cli",
    "gimbal_rt.identify.commission",
    "gimbal_rt.demo",
    "gimbal_rt.service.cli",
    "gimbal_rt.log.cli",
)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (exit 2), like every other error.

    Sub-command parsers are of the same class (``add_subparsers`` takes the parent's)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def user_error(exc: BaseException, args: argparse.Namespace | None = None) -> str | None:
    """The one-line message for an error a user can cause, or None for a bug."""
    import can

    from gimbal_rt.fieldbus.master import MasterError

    interface = getattr(args, "interface", None)
    channel = getattr(args, "channel", None)
    bus = f"bus {interface}" + (f" channel {channel}" if channel else "") if interface else None
    if isinstance(exc, MemoryError):
        text = f"out of memory ({exc or 'an allocation failed'})"
    elif isinstance(exc, OSError) and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror or exc}"
    elif isinstance(exc, can.CanError | OSError):
        text = f"{bus or 'bus'}: {exc}"
    elif isinstance(exc, ValueError | MasterError):
        text = str(exc) or type(exc).__name__
    else:
        return None
    # One line, whatever the message: a multi-line one is joined.
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="gimbal-rt",
        description="Real-time CiA-402 control of a 3-axis camera gimbal (LPV I-PD + sensor FTC).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        module: Any = importlib.import_module(name)
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        msg = user_error(exc, args)
        if msg is None or os.environ.get("GIMBAL_RT_TRACEBACK"):
            raise  # a bug: its traceback is what a developer needs
        print(f"gimbal-rt {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
