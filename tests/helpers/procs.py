"""Child processes of the end-to-end tests: their output lines collected by a thread (and copied
to a shared log, each prefixed by the child's name), waited for, and stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO

ROOT = Path(__file__).resolve().parents[2]


class LineReader:
    """The stdout lines of ``p`` (text mode, a pipe), collected by a daemon thread."""

    def __init__(self, p: subprocess.Popen[str], name: str = "", log: Path | None = None) -> None:
        self.p = p
        self.name = name
        self.lines: list[str] = []
        self._log: IO[str] | None = log.open("a") if log is not None else None
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            if self._log is not None:
                self._log.write(f"[{self.name}] {line}")
                self._log.flush()

    def join(self, timeout: float = 10) -> None:
        self._t.join(timeout)


class Proc(LineReader):
    """``argv`` started from the repository root (``env`` added to this process's), stdout and
    stderr as one stream of lines, copied to ``log``."""

    def __init__(self, name: str, argv: list[str], log: Path,
                 env: Mapping[str, str] | None = None) -> None:
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             cwd=ROOT, env=None if env is None else {**os.environ, **env},
                             bufsize=1)
        super().__init__(p, name, log)

    def wait_line(self, words: str, timeout: float, step: float = 0.02) -> bool:
        """A line holding ``words`` within ``timeout`` s (once the child has exited, after a
        moment for the reader to catch up)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(words in s for s in self.lines):
                return True
            if self.p.poll() is not None:
                time.sleep(0.1)
                return any(words in s for s in self.lines)
            time.sleep(step)
        return False

    def stop(self, sig: int = signal.SIGKILL) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self.join(5)
