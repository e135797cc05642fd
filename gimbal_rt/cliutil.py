"""What every command line of the project shares, below all of them.

Owns :func:`check_writable`, the check of an output file before a run starts, and
:func:`add_bus_options`, the ``--bus/-i/-c/-b`` options of every command that drives the
gimbal (sim, identify, commission), so they read and mean the same everywhere. The top-level
``gimbal-rt`` dispatcher (gimbal_rt/cli.py) and every sub-command's module (sim, synth, demo,
...) import it from here, so that no sub-command imports the dispatcher. Must not import
anything of gimbal_rt: it sits below every layer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_bus_options", "check_writable"]


def add_bus_options(p: argparse.ArgumentParser, default: str = "embedded") -> None:
    """``--bus none|embedded|external`` and the python-can bus ``-i/-c/-b`` of ``external``."""
    p.add_argument("--bus", choices=("none", "embedded", "external"), default=default,
                   help="none: the busless model, no fieldbus; embedded (default): the emulated "
                        "drives behind the master on a python-can virtual bus; external: the "
                        "drives already on the bus -i/-c (a drive-emulator process or real "
                        "drives)")
    p.add_argument("-i", "--interface", help="python-can interface of the bus (e.g. socketcan)")
    p.add_argument("-c", "--channel", help="python-can channel of the bus (e.g. can0)")
    p.add_argument("-b", "--bitrate", type=int, help="bit rate of the bus")


def check_writable(path: str | Path, option: str) -> None:
    """Refuse, before a run starts, an output file the run could not write at its end.

    An existing file is opened for append (never truncated: the run overwrites it only when it
    has something to write); a new one is created and removed again, which checks the folder.
    Raises ``ValueError("OPTION PATH: cannot write (why)")``.
    """
    p = Path(path)
    try:
        if p.is_dir():
            raise IsADirectoryError(21, "is a directory", str(p))
        if p.exists():
            with p.open("a"):
                pass
        else:
            with p.open("x"):
                pass
            p.unlink()
    except OSError as exc:
        raise ValueError(f"{option} {p}: cannot write ({exc.strerror or exc})") from None
