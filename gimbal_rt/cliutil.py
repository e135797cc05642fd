"""What every command line of the project shares, below all of them.

Owns :func:`check_writable`, the check of an output file before a run starts. The top-level
``gimbal-rt`` dispatcher (gimbal_rt/cli.py) and every sub-command's module (sim, synth, demo,
...) import it from here, so that no sub-command imports the dispatcher. Must not import
anything of gimbal_rt: it sits below every layer.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["check_writable"]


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
