"""sd_notify and the progress-fed watchdog (gimbal_rt.notify), against a real notify socket.

The test plays systemd: it binds an AF_UNIX datagram socket, hands its name to a child
process as NOTIFY_SOCKET (with WATCHDOG_USEC as systemd sets it from WatchdogSec=), and reads
what arrives. The child runs a stand-in cycle thread that kicks the watchdog with a growing
count until SIGUSR1 makes it hang (it stops counting but the process and the feeder thread
live on), which is exactly the failure a timer-fed watchdog would hide.

The message format and the abstract-namespace rule are sd_notify(3)'s, not this code's.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gimbal_rt.notify import Notifier, Watchdog, watchdog_interval

from helpers.netns import LO_MULTICAST, needs_unshare

WATCHDOG_USEC = 100_000  # 0.1 s deadline -> keep-alive every 0.05 s (half, sd_watchdog_enabled(3))
INTERVAL = WATCHDOG_USEC / 2e6

CHILD = textwrap.dedent("""
    import signal, threading, time
    from gimbal_rt.notify import Notifier, Watchdog

    hung = threading.Event()
    signal.signal(signal.SIGUSR1, lambda *_: hung.set())
    n = Notifier()
    wd = Watchdog(n)              # interval from WATCHDOG_USEC
    def cycle():                  # stand-in for the 1 kHz loop: kick once per cycle
        k = 0
        while True:
            if hung.is_set():     # the loop hangs: no more progress, process stays alive
                time.sleep(3600)
            k += 1
            wd.kick(k)
            time.sleep(0.001)
    threading.Thread(target=cycle, daemon=True).start()
    n.ready("holding")
    wd.start()
    time.sleep(60)
""")


def _recv_all(sock: socket.socket, duration: float) -> list[str]:
    """Every datagram that arrives within ``duration`` s, decoded."""
    out: list[str] = []
    end = time.monotonic() + duration
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            break
    return out


def _recv_until(sock: socket.socket, want: str, timeout: float) -> list[str]:
    got: list[str] = []
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            msg = sock.recv(4096).decode()
        except TimeoutError:
            break
        got.append(msg)
        if want in msg.splitlines():
            return got
    raise AssertionError(f"{want!r} not received within {timeout} s; got {got!r}")


def _bind(tmp_path: Path, abstract: bool) -> tuple[socket.socket, str]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"gimbal-rt-test-{os.getpid()}-{time.monotonic_ns()}"
        s.bind("\0" + name)
        return s, "@" + name
    path = str(tmp_path / "notify.sock")
    s.bind(path)
    return s, path


@pytest.fixture(params=[False, True], ids=["path", "abstract"])
def notify_socket(request: pytest.FixtureRequest, tmp_path: Path
                  ) -> Iterator[tuple[socket.socket, str]]:
    s, name = _bind(tmp_path, request.param)
    yield s, name
    s.close()


def test_ready_then_watchdog_only_while_cycle_progresses(
        notify_socket: tuple[socket.socket, str]) -> None:
    sock, name = notify_socket
    env = dict(os.environ, NOTIFY_SOCKET=name, WATCHDOG_USEC=str(WATCHDOG_USEC))
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-c", CHILD], env=env)
    try:
        first = _recv_until(sock, "READY=1", timeout=30.0)
        assert "STATUS=holding" in first[-1].splitlines()
        # progressing: keep-alives every INTERVAL; 20 intervals must bring at least 5
        # (a quarter of the nominal 20: the two shared cores stall now and then)
        alive = _recv_all(sock, 20 * INTERVAL)
        assert sum(m == "WATCHDOG=1" for m in alive) >= 5, alive
        # hang the loop; at most one keep-alive can still be on its way (count advanced
        # within the last interval before the hang)
        proc.send_signal(signal.SIGUSR1)
        settle = _recv_all(sock, 4 * INTERVAL)
        assert sum(m == "WATCHDOG=1" for m in settle) <= 1, settle
        hung = _recv_all(sock, 20 * INTERVAL)
        assert hung == [], f"keep-alives went on while the loop hung: {hung}"
        assert proc.poll() is None, "the child must still be alive (hung, not dead)"
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_watchdog_feed_once_counts_progress_not_time() -> None:
    sent: list[str] = []

    class Recorder(Notifier):
        def notify(self, *fields: str) -> bool:
            sent.extend(fields)
            return True

    wd = Watchdog(Recorder(env={}), interval=1.0)
    assert wd.feed_once() is False          # no cycle yet
    wd.kick(1)
    assert wd.feed_once() is True
    assert wd.feed_once() is False          # no progress since: nothing sent
    wd.kick(2)
    wd.kick(3)
    assert wd.feed_once() is True
    assert sent == ["WATCHDOG=1", "WATCHDOG=1"]
    assert (wd.sent, wd.skipped) == (2, 2)


def test_watchdog_interval_from_environment() -> None:
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == 1.0
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 1.0
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None


def test_notifier_without_systemd_is_a_no_op() -> None:
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.stopping() is False
    wd = Watchdog(n, interval=None)
    wd.interval = None
    wd.start()  # no watchdog requested: no thread
    wd.stop()


def test_notifier_messages_and_bad_socket_name(tmp_path: Path) -> None:
    sock, name = _bind(tmp_path, abstract=False)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": name})
        assert n.status("moving to goal 7\nsecond line dropped")
        assert n.stopping("shutting down")
        n.close()
        assert _recv_all(sock, 0.5) == ["STATUS=moving to goal 7",
                                        "STOPPING=1\nSTATUS=shutting down"]
    finally:
        sock.close()
    with pytest.raises(ValueError, match="NOTIFY_SOCKET"):
        Notifier(env={"NOTIFY_SOCKET": "relative/path"})
    # systemd gone: sending fails quietly (the service must not die of it)
    assert Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "absent.sock")}).ready() is False


# ------------------------------------------------------------------ the real service
SERVICE_TOML = """
id = "notify"
[bus]
interface = "udp_multicast"
[zenoh]
listen = ["tcp/127.0.0.1:7447"]
[log]
enabled = false
# relaxations of a loaded shared VM without SCHED_FIFO (as tests/test_service_e2e.py): only a
# dead bus may stop the gimbal, never a stall of the machine
[health]
missed_tpdo = 50
overruns = 0
[fieldbus]
sync_watchdog = false
"""
SERVICE_WATCHDOG_USEC = 200_000  # keep-alive every 0.1 s
SERVICE_INTERVAL = SERVICE_WATCHDOG_USEC / 2e6


@needs_unshare
def test_service_ready_then_watchdog_stops_when_its_cycle_hangs(tmp_path: Path) -> None:
    """`gimbal-rt run` itself (drive-emulator beside it on udp_multicast, in a private
    namespace; the notify socket is a path, so it crosses the namespace): READY=1, keep-alives
    while the cycle runs, none once the test hook (GIMBAL_RT_TEST_HANG_SIGNAL=USR1) hung the
    cycle's thread, the process still alive."""
    root = Path(__file__).resolve().parent.parent
    cfg = tmp_path / "svc.toml"
    cfg.write_text(SERVICE_TOML)
    pidfile = tmp_path / "svc.pid"
    py = sys.executable
    script = (f"{LO_MULTICAST};"
              f" {py} -m drive_emulator.cli -i udp_multicast > {tmp_path}/emu.log 2>&1 & EMU=$!;"
              f" {py} -m gimbal_rt.cli run --config {cfg} > {tmp_path}/svc.log 2>&1 & SVC=$!;"
              f" echo $SVC > {pidfile}; wait $SVC; kill $EMU; wait $EMU")
    sock, name = _bind(tmp_path, abstract=False)
    env = dict(os.environ, NOTIFY_SOCKET=name, WATCHDOG_USEC=str(SERVICE_WATCHDOG_USEC),
               GIMBAL_RT_TEST_HANG_SIGNAL="USR1", PYTHONPATH=str(root))
    env.pop("WATCHDOG_PID", None)
    shell = subprocess.Popen(["unshare", "-rn", "sh", "-c", script], env=env, cwd=root,
                             start_new_session=True)
    pid = None
    try:
        first = _recv_until(sock, "READY=1", timeout=60.0)
        assert any(line.startswith("STATUS=gimbal notify: holding")
                   for line in first[-1].splitlines()), first
        pid = int(pidfile.read_text())
        alive = _recv_all(sock, 20 * SERVICE_INTERVAL)
        # nominal 20; at least 5 (a quarter: the shared cores stall now and then)
        assert sum(m == "WATCHDOG=1" for m in alive) >= 5, alive
        os.kill(pid, signal.SIGUSR1)
        settle = _recv_all(sock, 4 * SERVICE_INTERVAL)
        assert sum(m == "WATCHDOG=1" for m in settle) <= 1, settle
        hung = _recv_all(sock, 20 * SERVICE_INTERVAL)
        assert "WATCHDOG=1" not in hung, f"keep-alives went on while the cycle hung: {hung}"
        os.kill(pid, 0)  # still alive (hung, not dead): raises if it died
    finally:
        if pid is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            shell.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(shell.pid, signal.SIGKILL)
            shell.wait(timeout=5)
        sock.close()
