"""The MCAP log survives a stop and a failing disk (issue 20), on the real service.

The service (gimbal_rt.service.Service, as ``gimbal-rt run`` builds it) runs in a child process
(it installs signal handlers: it must own a main thread) on a python-can ``virtual`` bus with
the emulated drives (drive_emulator) in a thread of that process, its MCAP log in a temporary
folder, zenoh on a free loopback port; the child is the leader of its own process group, as a
shell makes a foreground job. Then:
- SIGTERM, or SIGINT (what a terminal's Ctrl-C sends), to the whole process group: exit 0, no
  traceback, no "Fatal Python error", and a complete log that ``gimbal-rt replay --verify``
  accepts (the writer process ignores both signals and is in a session of its own: the service
  ends it after the last row);
- a service SIGKILLed: its writer (out of the group's reach) notices and finishes the file;
- a full disk (a 8 MiB tmpfs in a private mount namespace, ``unshare -rm``, filled once the
  service is up): the writer dies of ENOSPC; ``log_failed`` is published and printed within
  1 s of its death, status names the failure and counts the cycles the log cannot hold, and
  control goes on (the cycle count grows, the state stays).

Real time is not asked for (priority 0, no mlockall) and the health limits are loose (the
drives and the service share one interpreter on a shared 2-core VM): only the test stops it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main

from helpers.inproc import drives_beside
from helpers.net import free_port, query, zenoh_client
from helpers.netns import unshare_works

ROOT = Path(__file__).resolve().parent.parent
START_S = 240.0  # start-up: seconds when quiet, a minute or more on a loaded machine
FILL_TRIGGER = "fill-now"


# ------------------------------------------------------------------ the child (the service)
def child(work: Path, zport: int, fill: bool) -> int:
    """The service with its drives (see the docstring); ``fill``: once ``work/fill-now``
    exists, fill the log's file system, then print ``child: filled <monotonic time>``."""
    from gimbal_rt.service.service import Service

    with drives_beside(work, zport, "sv", "survival") as drives:
        if fill:
            threading.Thread(target=_fill, args=(work,), daemon=True).start()
        return Service(drives.cfg).run()


def _fill(work: Path) -> None:
    while not (work / FILL_TRIGGER).exists():
        time.sleep(0.01)
    fd = os.open(work / "logs" / "ballast", os.O_WRONLY | os.O_CREAT, 0o600)
    for block in (1 << 16, 1 << 12):  # then what is left, page by page
        while True:
            try:
                os.write(fd, b"\0" * block)
            except OSError:
                break
    sys.stdout.write(f"child: filled {time.monotonic()!r}\n")
    sys.stdout.flush()


# ------------------------------------------------------------------ the test's side
class _Run:
    """A child started in a process group of its own; its output lines, each with the
    monotonic time it was read."""

    def __init__(self, work: Path, zport: int, prefix: list[str] | None = None,
                 fill: bool = False, script: str = __file__) -> None:
        """``script``: the file whose ``child`` mode runs the service (tests/
        test_helper_watch.py has one with its own hooks)."""
        argv = [sys.executable, script, "child", str(work), str(zport)] + (
            ["fill"] if fill else [])
        if prefix is not None:  # a shell command's start: the child's command line ends it
            argv = [*prefix[:-1], f"{prefix[-1]} {' '.join(argv)}"]
        self.p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True,
                                  env={**os.environ, "PYTHONPATH": str(ROOT)})
        self.lines: list[tuple[float, str]] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def wait_for(self, words: str, timeout: float) -> tuple[float, str] | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = next((x for x in self.lines if words in x[1]), None)
            if hit is not None:
                return hit
            if self.p.poll() is not None:
                self._t.join(2)
                return next((x for x in self.lines if words in x[1]), None)
            time.sleep(0.01)
        return None

    def end(self, sig: int, group: bool = True, timeout: float = 30) -> int:
        if self.p.poll() is None:
            if group:
                os.killpg(self.p.pid, sig)
            else:
                self.p.send_signal(sig)
        try:
            code = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.p.pid, signal.SIGKILL)
            code = self.p.wait(10)
        self._t.join(5)
        return code

    def text(self) -> str:
        return "\n".join(s for _, s in self.lines)


def _writer_pid(pid: int) -> int | None:
    """The child process of ``pid`` that runs gimbal_rt.log.writer (/proc, any thread's)."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        for c in (task / "children").read_text().split():
            try:
                cmd = Path(f"/proc/{c}/cmdline").read_bytes()
            except OSError:
                continue
            if b"gimbal_rt.log.writer" in cmd:
                return int(c)
    return None


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for a reaper)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _rows(log: Path) -> int:
    with open(log, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages(topics=["/gimbal/cycle"]))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_to_the_process_group_leaves_a_complete_log(
        tmp_path: Path, sig: int, capsys: pytest.CaptureFixture[str]) -> None:
    run = _Run(tmp_path, free_port())
    try:
        ready = run.wait_for("ready:", START_S)
        assert ready is not None, run.text()
        writer = _writer_pid(run.p.pid)
        assert writer is not None and os.getpgid(writer) != run.p.pid, "writer in the group"
        time.sleep(1.0)
    finally:
        code = run.end(sig)
    out = run.text()
    assert code == 0, out
    for bad in ("Traceback", "Fatal Python error", "KeyboardInterrupt", "log writer failed",
                "warning: closing"):
        assert bad not in out, out
    assert not _alive(writer), "the writer outlived the service"
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 1, out
    with open(logs[0], "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished: summary and footer
    assert main(["replay", str(logs[0]), "--verify"]) == 0, capsys.readouterr().err
    replayed = capsys.readouterr().out
    assert f"{_rows(logs[0])} cycles identical" in replayed, replayed


def test_a_writer_whose_service_is_killed_finishes_the_file_and_ends(tmp_path: Path) -> None:
    zport = free_port()
    run = _Run(tmp_path, zport)
    session = None
    try:
        assert run.wait_for("ready:", START_S) is not None, run.text()
        writer = _writer_pid(run.p.pid)
        assert writer is not None
        time.sleep(1.0)
        session = zenoh_client(zport)
        k = query(session, "gimbal/sv/status")["k"]  # cycles run, by the cycle's own count
        time.sleep(0.2)  # the rows of those cycles handed over to the writer
    finally:
        if session is not None:
            session.close()
        run.end(signal.SIGKILL)  # the group: the writer, in its own session, is not in it
    end = time.monotonic() + 10
    while _alive(writer) and time.monotonic() < end:
        time.sleep(0.02)
    assert not _alive(writer), "the writer was left behind"
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 1
    with open(logs[0], "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished, not cut short
    assert _rows(logs[0]) >= k > 0  # every cycle run before the status query is in the file


needs_unshare_m = pytest.mark.skipif(
    not unshare_works(), reason="unshare -r does not work on this machine")


@needs_unshare_m
def test_a_full_disk_is_a_health_event_at_once_and_control_goes_on(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    zport = free_port()
    # a private mount namespace: the tmpfs exists only for the service
    run = _Run(tmp_path, zport, prefix=["unshare", "-rm", "sh", "-c",
                                        f"mount -t tmpfs -o size=8m tmpfs {logs} && exec"],
               fill=True)
    session = None
    events: list[tuple[float, dict[str, Any]]] = []
    try:
        assert run.wait_for("ready:", START_S) is not None, run.text()
        writer = _writer_pid(run.p.pid)
        assert writer is not None
        session = zenoh_client(zport)
        sub = session.declare_subscriber(  # noqa: F841 - kept alive until the session closes
            "gimbal/sv/events",
            lambda s: events.append((time.monotonic(), json.loads(s.payload.to_bytes()))))
        before = query(session, "gimbal/sv/status")
        assert before["log"]["state"] == "ok", before
        (tmp_path / FILL_TRIGGER).touch()
        filled = run.wait_for("child: filled", 30)
        assert filled is not None, run.text()
        end = time.monotonic() + 10
        while _alive(writer) and time.monotonic() < end:
            time.sleep(0.005)
        t_exit = time.monotonic()
        assert not _alive(writer), "the writer did not fail on a full disk"
        printed = run.wait_for("log_failed", 10)
        assert printed is not None, run.text()
        end = time.monotonic() + 5
        while not any(e["kind"] == "log_failed" for _, e in events) and time.monotonic() < end:
            time.sleep(0.01)
        published = next((x for x in events if x[1]["kind"] == "log_failed"), None)
        assert published is not None, events
        t_full = float(filled[1].split()[-1])
        print(f"disk full -> writer gone {t_exit - t_full:.3f} s; -> printed "
              f"{printed[0] - t_full:.3f} s, published {published[0] - t_full:.3f} s")
        assert printed[0] - t_exit < 1.0 and published[0] - t_exit < 1.0  # the bound
        assert "No space left" in published[1]["error"], published
        first = query(session, "gimbal/sv/status")
        time.sleep(0.5)
        second = query(session, "gimbal/sv/status")
    finally:
        if session is not None:
            session.close()
        code = run.end(signal.SIGTERM, group=False)
    out = run.text()
    for st in (first, second):
        assert st["ok"] is True and st["state"] == before["state"], st  # control goes on
        assert st["log"]["state"] == "failed" and "No space left" in st["log"]["error"], st
    assert second["k"] > first["k"] > before["k"], (before, first, second)
    # every cycle since the failure is one the log lost, counted
    lost = second["log"]["dropped"] - first["log"]["dropped"]
    assert lost >= second["k"] - first["k"] > 0, (first, second)
    assert code == 0, out
    for bad in ("Traceback", "Fatal Python error"):
        assert bad not in out, out


if __name__ == "__main__":
    if sys.argv[1] == "child":
        raise SystemExit(child(Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4:] == ["fill"]))
    raise SystemExit(f"unknown mode {sys.argv[1]!r}")
