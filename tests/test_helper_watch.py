"""Helpers that cannot die silently (issue 24): each helper of the service killed, for real.

The log writer (a process: SIGKILLed), the pipe its event forwarder writes to (broken: the
forwarder's next write gets EPIPE), the zenoh publisher (its stdout echo raises OSError), the
command worker and the goal parser: each death is a ``helper_failed`` event and a restart
(``helper_restarted``), within the budget of gimbal_rt.log.sink.RESTARTS per
RESTART_WINDOW_S; past it the helper is failed for good and said so. First on the parts
themselves (a RotatingMcapSink and its writer process; a ZenohIO on a real loopback session),
then on the whole service in a child process (as in tests/test_log_survival.py): status
``helpers`` names each death, the events topic says it, the log records it, the state goes on
being published and the log goes on in a new file of its series.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from test_log_survival import START_S, _alive, _Run, _writer_pid
from test_service_zenoh import FakeCycle, plain_client

from gimbal_rt.cycle.inbox import GoalInbox
from gimbal_rt.log.recover import recover
from gimbal_rt.log.sink import HelperWatch, RotatingMcapSink
from gimbal_rt.service.config import ZenohSection
from gimbal_rt.service.zenoh_io import EventSink, StateSink, ZenohIO, open_session, zenoh_config

from helpers.inproc import drives_beside
from helpers.net import free_port, query, zenoh_client

DEADLINE_S = 60.0  # a death seen and a new helper running (a writer process starts in
# about 1 s when quiet, 10 s or more on this 2-CPU VM under load): generous


def _until(pred: Callable[[], Any], timeout: float = DEADLINE_S) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(0.01)
    return pred()


def _rows(n: int, start: int = 0) -> list[tuple[float, ...]]:
    from gimbal_rt.cycle.record import NCOL

    out = []
    for k in range(start, start + n):
        r = [0.5] * NCOL
        r[0], r[1] = float(k), k * 1e-3
        out.append(tuple(r))
    return out


def _finished(path: Path) -> bool:
    """The file has its summary and footer (its writer finished it)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # mcap's errors for a file cut short
        return False


def _read(path: Path, topic: str) -> list[Any]:
    """``topic``'s messages; a file its writer did not finish (killed) read through
    gimbal_rt.log.recover (what it had flushed)."""
    if not _finished(path):
        fixed = path.with_name(path.stem + ".recovered")
        if not fixed.exists():
            recover(path, fixed)
        path = fixed
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


class _Log:
    """A rotating sink whose watch reports into a list and into the sink's own log, as the
    service wires it."""

    def __init__(self, work: Path, restarts: int = 3) -> None:
        self.said: list[tuple[str, dict[str, Any]]] = []
        self.sink: RotatingMcapSink | None = None

        def report(kind: str, data: dict[str, Any]) -> None:
            self.said.append((kind, data))
            if self.sink is not None:
                self.sink.log_event(kind, data)
        self.watch = HelperWatch(report, restarts=restarts)
        # normal scheduling: a SCHED_IDLE writer starves on this shared VM under load, and
        # what is tested here is the watch, not the writer's priority
        self.sink = RotatingMcapSink(work, prefix="w", watch=self.watch, idle=False)
        self.failed: list[dict[str, Any]] = []
        self.sink.on_failure(self.failed.append)

    def kinds(self, kind: str) -> list[dict[str, Any]]:
        return [d for k, d in self.said if k == kind]


def _files(work: Path) -> list[Path]:
    return sorted(work.glob("w-*-[0-9][0-9][0-9][0-9].mcap"))


# ------------------------------------------------------------------ the log, on its own
def test_a_killed_writer_is_restarted_on_a_new_file_and_the_log_goes_on(tmp_path: Path) -> None:
    log = _Log(tmp_path)
    sink = log.sink
    assert sink is not None
    for row in _rows(100):
        sink.on_cycle(row)
    pid = sink._proc.pid
    assert _until(lambda: sink.rows.pending() == 0)  # the first writer took them
    time.sleep(1.0)  # past its flush (0.5 s): those rows are in file 0
    os.kill(pid, signal.SIGKILL)
    assert _until(lambda: log.kinds("helper_restarted")), log.said
    failed = log.kinds("helper_failed")
    assert len(failed) == 1 and failed[0]["helper"] == "log-writer", log.said
    assert "exit code -9" in failed[0]["error"] and failed[0]["restart"] is True, failed
    assert sink._proc.pid != pid and _alive(sink._proc.pid)
    for row in _rows(200, start=100):
        sink.on_cycle(row)
    h = sink.health()
    assert h["state"] == "ok" and h["restarts"] == 1, h
    assert log.watch.snapshot()["log-writer"]["state"] == "restarted"
    assert log.watch.snapshot()["log-writer"]["restarts"] == 1
    sink.close()
    files = _files(tmp_path)
    assert [f.name[-9:] for f in files] == ["0000.mcap", "0001.mcap"], files
    assert log.kinds("helper_restarted")[0]["file"] == str(files[1])
    first = [c["cycle"] for c in _read(files[0], "/gimbal/cycle")]  # killed: recovered
    second = [c["cycle"] for c in _read(files[1], "/gimbal/cycle")]
    assert first == list(range(100))  # flushed before the kill
    assert second == list(range(100, 300))  # every row after the restart, in the new file
    said = [e["kind"] for e in _read(files[1], "/gimbal/events")]
    assert "helper_failed" in said and "helper_restarted" in said, said  # the log records it
    assert log.failed == []  # a crash is not a failure of the log


def test_a_broken_forwarder_pipe_restarts_the_writer_and_resends_the_batch(
        tmp_path: Path) -> None:
    log = _Log(tmp_path)
    sink = log.sink
    assert sink is not None
    for row in _rows(50):
        sink.on_cycle(row)
    old = sink._proc
    r, w = os.pipe()  # a pipe nobody reads: the forwarder's next write gets EPIPE
    os.close(r)
    os.dup2(w, sink._stdin.fileno())  # the same fd number, now that broken pipe
    os.close(w)
    sink.log_event("marker", {"n": 1})
    assert _until(lambda: log.kinds("helper_restarted")), log.said
    failed = log.kinds("helper_failed")
    assert failed and failed[0]["helper"] in ("log-events", "log-writer"), failed
    assert _until(lambda: not _alive(old.pid)), "the old writer still reads the rings"
    for row in _rows(50, start=50):
        sink.on_cycle(row)
    sink.close()
    files = _files(tmp_path)
    assert len(files) == 2, files
    assert _finished(files[0]) and _finished(files[1])  # the old writer handed over cleanly
    cycles = [c["cycle"] for f in files for c in _read(f, "/gimbal/cycle")]
    assert cycles[-50:] == list(range(50, 100))
    markers = [e for f in files for e in _read(f, "/gimbal/events") if e["kind"] == "marker"]
    assert len(markers) == 1, markers  # sent once more, to the new writer
    print(f"seen by {failed[0]['helper']}: {failed[0]['error']}")


def test_a_writer_that_dies_again_at_once_is_failed_and_says_so(tmp_path: Path) -> None:
    log = _Log(tmp_path, restarts=1)
    sink = log.sink
    assert sink is not None
    os.kill(sink._proc.pid, signal.SIGKILL)
    assert _until(lambda: log.kinds("helper_restarted"))
    os.kill(sink._proc.pid, signal.SIGKILL)  # the second death within the window
    assert _until(lambda: log.failed), log.said
    last = log.kinds("helper_failed")[-1]
    assert last["restart"] is False and "restarts within" in last["why_not"], last
    assert sink.health()["state"] == "failed"
    assert log.watch.snapshot()["log-writer"]["state"] == "failed"
    with pytest.raises(OSError):
        sink.close()


def test_the_budget_forgets_restarts_older_than_its_window() -> None:
    now = [0.0]
    said: list[str] = []
    watch = HelperWatch(lambda k, d: said.append(k), restarts=2, window_s=60.0,
                        clock=lambda: now[0])
    assert watch.died("h", "e1") and watch.died("h", "e2")
    assert not watch.died("h", "e3")  # a third within 60 s
    now[0] = 61.0
    assert watch.died("h", "e4")  # the first two are older than the window
    assert not watch.died("h", "e5", why_not="cannot")
    assert said == ["helper_failed"] * 5


# ------------------------------------------------------------------ the zenoh helpers
class _Io:
    def __init__(self, echo: Callable[[Any], None]) -> None:
        self.port = free_port()
        self.said: list[tuple[str, dict[str, Any]]] = []
        self.events = EventSink()
        self.lost: list[str] = []

        def report(kind: str, data: dict[str, Any]) -> None:
            self.said.append((kind, data))
            self.events.local(kind, data)
        self.watch = HelperWatch(report)
        self.inbox = GoalInbox()
        self.cycle = FakeCycle(self.inbox)
        self.state = StateSink(every=1)
        section = ZenohSection(listen=(f"tcp/127.0.0.1:{self.port}",))
        self.io = ZenohIO(open_session(zenoh_config(section), "test"), "hw", self.inbox,
                          lambda: {"helpers": self.watch.snapshot()}, self.state, self.events,
                          state_hz=100.0, echo=echo, watch=self.watch,
                          on_lost=lambda n, e: self.lost.append(n))
        self.client = plain_client(self.port)
        self.states: list[float] = []
        self.published: list[dict[str, Any]] = []
        self._subs = [
            self.client.declare_subscriber("gimbal/hw/state",
                                           lambda s: self.states.append(time.monotonic())),
            self.client.declare_subscriber("gimbal/hw/events", lambda s: self.published.append(
                json.loads(s.payload.to_bytes())))]

    def feed(self, stop: threading.Event) -> None:
        k = 0
        while not stop.wait(0.005):
            row = list(_rows(1, start=k)[0])
            self.state.on_cycle(tuple(row))
            self.state.idle()
            k += 1

    def close(self) -> None:
        self.client.close()
        self.io.close()
        self.cycle.stop()


def test_a_publisher_whose_echo_raises_is_restarted_and_state_goes_on() -> None:
    raised = threading.Event()

    def echo(msg: Any) -> None:
        if msg.get("kind") == "boom" and not raised.is_set():
            raised.set()
            raise BrokenPipeError(errno.EPIPE, "Broken pipe (stdout)")

    rig = _Io(echo)
    stop = threading.Event()
    feeder = threading.Thread(target=rig.feed, args=(stop,), daemon=True)
    feeder.start()
    try:
        assert _until(lambda: len(rig.states) > 5)
        rig.events.local("boom", {})
        assert _until(lambda: any(k == "helper_restarted" for k, _ in rig.said)), rig.said
        failed = [d for k, d in rig.said if k == "helper_failed"]
        assert failed[0]["helper"] == "zenoh-publisher" and "BrokenPipe" in failed[0]["error"]
        t_restart = time.monotonic()
        assert _until(lambda: sum(t > t_restart for t in rig.states) >= 10)  # state goes on
        kinds = [e["kind"] for e in rig.published]
        assert _until(lambda: "helper_restarted" in [e["kind"] for e in rig.published]), kinds
        replies = list(rig.client.get("gimbal/hw/status", timeout=5.0))
        assert replies and replies[0].ok is not None
        body = json.loads(replies[0].ok.payload.to_bytes())
        assert body["helpers"]["zenoh-publisher"] == {
            "state": "restarted", "restarts": 1, "error": failed[0]["error"]}, body
        assert rig.lost == []
    finally:
        stop.set()
        feeder.join(2)
        rig.close()


def test_a_helper_that_keeps_dying_is_failed_and_the_service_told() -> None:
    def echo(msg: Any) -> None:
        raise OSError(errno.EIO, "stdout gone")

    rig = _Io(echo)
    try:
        # every event echoed raises, the helper_* events too: the restarted publisher dies
        # on the first of them, a failure that recurs at once, until the budget (3) is spent
        rig.events.local("boom", {})
        assert _until(lambda: rig.lost == ["zenoh-publisher"]), rig.said
        assert rig.watch.snapshot()["zenoh-publisher"]["state"] == "failed"
        assert rig.watch.snapshot()["zenoh-publisher"]["restarts"] == 3
        failed = [d for k, d in rig.said if k == "helper_failed"]
        assert [d["restart"] for d in failed] == [True, True, True, False], failed
        assert "3 restarts within 60 s" in failed[-1]["why_not"], failed[-1]
    finally:
        rig.close()


def test_the_command_worker_and_goal_parser_are_restarted_too() -> None:
    rig = _Io(lambda m: None)
    try:
        # a BaseException, which no per-input handler takes: the thread itself ends
        def boom(*a: Any, **k: Any) -> None:
            raise SystemExit("test: the helper ends")

        rig.io._command = boom  # type: ignore[method-assign]
        rig.io._take_goal = boom  # type: ignore[method-assign]
        list(rig.client.get("gimbal/hw/command", payload=b'{"command": "stop"}', timeout=1.0))
        rig.client.put("gimbal/hw/goal", b'{"target": [0, 0, 0], "arrive": 1}')
        assert _until(lambda: {d["helper"] for k, d in rig.said if k == "helper_restarted"}
                      >= {"zenoh-commands", "zenoh-goals"}), rig.said
        assert all(t.is_alive() for t in rig.io._threads)
    finally:
        rig.close()


# ------------------------------------------------------------------ the whole service
ECHO_RAISE = "echo-raise"
BREAK_PIPE = "break-pipe"


def _why(status: dict[str, Any], run: _Run) -> str:
    """What a failed wait shows: the helpers, the log, the lines about helpers."""
    lines = [s for s in run.text().splitlines() if "helper" in s or "log" in s]
    return f"{status.get('helpers')}\n{status.get('log')}\n" + "\n".join(lines[-20:])


def child(work: Path, zport: int) -> int:
    """The service of tests/test_log_survival.py with two hooks: a file ``echo-raise`` makes
    its stdout echo raise BrokenPipeError once (on the publisher's thread); ``break-pipe``
    breaks the pipe its log's forwarder writes to."""
    from gimbal_rt.service.service import Service

    with drives_beside(work, zport, "sv", "helpers") as drives:
        return _serve(work, drives.cfg, drives.stop, Service)


def _serve(work: Path, cfg: Any, stop: threading.Event, service: Any) -> int:
    """The service with the test hooks (see :func:`child`) until it ends."""
    lock = threading.Lock()

    def out(s: str) -> None:
        trigger = work / ECHO_RAISE
        if threading.current_thread().name == "zenoh-publisher" and trigger.exists():
            trigger.unlink()
            raise BrokenPipeError(errno.EPIPE, "Broken pipe (test hook: stdout)")
        with lock:
            sys.stdout.write(s + "\n")
            sys.stdout.flush()

    def breaker() -> None:
        while not stop.is_set():
            if (work / BREAK_PIPE).exists():
                (work / BREAK_PIPE).unlink()
                sink = made[0]
                r, w = os.pipe()
                os.close(r)
                os.dup2(w, sink._stdin.fileno())
                os.close(w)
                sink.log_event("test_pipe_broken", {})
                out("child: pipe broken")
            time.sleep(0.01)

    made: list[RotatingMcapSink] = []  # the service's log sink (gc.freeze hides it from gc)
    init = RotatingMcapSink.__init__

    def remember(self: RotatingMcapSink, *a: Any, **kw: Any) -> None:
        made.append(self)
        init(self, *a, **kw)
    RotatingMcapSink.__init__ = remember  # type: ignore[method-assign]
    threading.Thread(target=breaker, daemon=True).start()
    return int(service(cfg, out=out).run())


def test_each_helper_of_the_service_killed_is_an_event_a_restart_and_counted(
        tmp_path: Path) -> None:
    zport = free_port()
    run = _Run(tmp_path, zport, script=__file__)
    session = None
    events: list[dict[str, Any]] = []
    states: list[float] = []
    try:
        assert run.wait_for("ready:", START_S) is not None, run.text()
        session = zenoh_client(zport)
        subs = [session.declare_subscriber(  # noqa: F841 - alive until the session closes
            "gimbal/sv/events", lambda s: events.append(json.loads(s.payload.to_bytes()))),
            session.declare_subscriber("gimbal/sv/state",
                                       lambda s: states.append(time.monotonic()))]

        def said(kind: str, helper: str | tuple[str, ...]) -> list[dict[str, Any]]:
            names = (helper,) if isinstance(helper, str) else helper
            return [e for e in events if e["kind"] == kind and e.get("helper") in names]

        before = query(session, "gimbal/sv/status")
        assert {"zenoh-publisher", "zenoh-commands", "zenoh-goals", "log-writer",
                "log-events", "log-answers"} <= set(before["helpers"]), before
        assert all(h["state"] == "running" for h in before["helpers"].values()), before

        # 1. the writer process SIGKILLed
        writer = _writer_pid(run.p.pid)
        assert writer is not None
        os.kill(writer, signal.SIGKILL)
        # seen by the thread reading its answers or by the forwarder's next write, whichever
        # comes first: both name the writer's exit
        assert _until(lambda: query(session, "gimbal/sv/status")["log"]["restarts"] == 1), _why(
            query(session, "gimbal/sv/status"), run)
        assert _until(lambda: said("helper_restarted", "log-writer")), _why({}, run)
        assert "exit code -9" in said("helper_failed", "log-writer")[0]["error"], events
        st = query(session, "gimbal/sv/status")
        k_kill = st["k"]
        assert st["helpers"]["log-writer"]["state"] == "restarted", st
        assert st["helpers"]["log-writer"]["restarts"] == 1, st
        assert st["log"]["state"] == "ok", st
        assert run.wait_for("helper_restarted helper='log-writer'", 5), run.text()  # printed
        new_writer = _writer_pid(run.p.pid)
        assert new_writer is not None and new_writer != writer

        # 2. the publisher's stdout echo raises (OSError)
        (tmp_path / ECHO_RAISE).touch()
        query(session, "gimbal/sv/command", {"target": [0.1, -0.05, 0.21], "arrive": 1.0})
        assert _until(lambda: said("helper_restarted", "zenoh-publisher")), events
        failed = said("helper_failed", "zenoh-publisher")
        assert failed and "BrokenPipeError" in failed[0]["error"], failed
        t_restart = time.monotonic()
        assert _until(lambda: sum(t > t_restart for t in states) >= 20), len(states)
        st = query(session, "gimbal/sv/status")  # status keeps answering
        assert st["ok"] is True and st["k"] > k_kill, st
        assert st["helpers"]["zenoh-publisher"]["restarts"] == 1, st

        # 3. the forwarder's pipe broken
        (tmp_path / BREAK_PIPE).touch()
        assert run.wait_for("child: pipe broken", DEADLINE_S), run.text()
        assert _until(lambda: said("helper_restarted", ("log-events", "log-writer"))
                      and query(session, "gimbal/sv/status")["log"]["restarts"] == 2), events
        st = query(session, "gimbal/sv/status")
        k_pipe = st["k"]
        assert st["log"]["state"] == "ok", st
        time.sleep(1.0)  # rows after it, flushed into the third file
        last = query(session, "gimbal/sv/status")
    finally:
        if session is not None:
            session.close()
        code = run.end(signal.SIGTERM, group=False)
    out = run.text()
    assert code == 0, out
    for bad in ("Traceback", "Fatal Python error"):
        assert bad not in out, out
    files = sorted((tmp_path / "logs").glob("*.mcap"))
    assert [f.name[-9:] for f in files] == ["0000.mcap", "0001.mcap", "0002.mcap"], files
    assert _finished(files[1]) and _finished(files[2])  # handed over, then closed at the end
    # the service's writer runs SCHED_IDLE: on a busy machine the second may have been given
    # no CPU before its hand-over, so the rows after the kill are in the second or the third
    after = [c["cycle"] for f in files[1:] for c in _read(f, "/gimbal/cycle")]
    assert any(k > k_kill for k in after), (k_kill, after[-1:])  # logged after the kill
    assert max(after) >= last["k"] > k_pipe, (k_pipe, after[-1:])  # and after the pipe
    logged = [e for f in files[1:] for e in _read(f, "/gimbal/events")]
    kinds = {(e["kind"], e["data"].get("helper")) for e in logged}
    assert ("helper_restarted", "log-writer") in kinds, kinds  # the log records it
    assert ("helper_restarted", "zenoh-publisher") in kinds, kinds
    print(f"log files {[f.name for f in files]}; last status helpers {last['helpers']}")


if __name__ == "__main__":
    if sys.argv[1] == "child":
        raise SystemExit(child(Path(sys.argv[2]), int(sys.argv[3])))
    raise SystemExit(f"unknown mode {sys.argv[1]!r}")
