"""systemd service notification (sd_notify) and a watchdog fed by the cycle's progress.

Owns :class:`Notifier` (the notify protocol: one AF_UNIX datagram per message to
``$NOTIFY_SOCKET``) and :class:`Watchdog` (sends ``WATCHDOG=1`` only while the cycle advances).
Must not touch the cycle, the bus or zenoh; it knows nothing but a counter handed to it.

Choice: the few lines of the protocol, written here, rather than a library. The protocol is a
datagram of ``KEY=VALUE`` lines to the socket systemd names in ``NOTIFY_SOCKET`` (a path, or
an abstract-namespace name written with a leading ``@``), see ``sd_notify(3)``. The PyPI
candidates are ``sdnotify`` (pure Python, last release 2017, unmaintained) and
``systemd-python`` (needs libsystemd headers to build, and pulls the journal bindings in);
neither is worth a dependency for about twenty lines that tests exercise directly.

Messages used: ``READY=1`` (start-up done: bus up, drives enabled, zenoh declared),
``STATUS=...`` (one line shown by ``systemctl status``), ``WATCHDOG=1`` (keep-alive),
``STOPPING=1`` (orderly shut-down begun). ``WATCHDOG_USEC`` (set by systemd from the unit's
``WatchdogSec=``) gives the deadline; the feeder sends at half of it, as ``sd_watchdog_enabled(3)``
recommends. ``WATCHDOG_PID``, when set, must be our pid, else the watchdog is not ours.

The watchdog must show that the *cycle* runs, not that a timer does: :meth:`Watchdog.kick` is
called from a sink on the cycle's thread with the cycle count (O(1): one attribute store, no
lock, no I/O); the feeder thread sends ``WATCHDOG=1`` only if the count moved since its last
send. A hung loop stops the count, the keep-alives stop, and systemd restarts the service
after ``WatchdogSec``.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Mapping

__all__ = ["Notifier", "Watchdog", "watchdog_interval"]


class Notifier:
    """Sends sd_notify messages; a no-op when not started by systemd (no ``NOTIFY_SOCKET``)."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None
        if not path:
            self._address = None
        elif path.startswith("@"):
            self._address = b"\0" + path[1:].encode()  # Linux abstract namespace
        elif path.startswith("/"):
            self._address = path
        else:
            raise ValueError(f"NOTIFY_SOCKET must be an absolute path or @name, got {path!r}")
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()  # one datagram at a time from feeder and main thread

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, *fields: str) -> bool:
        """Send ``fields`` (``"READY=1"``, ...) as one datagram; False when not under systemd.

        A send error (systemd gone, socket full) is swallowed and reported as False: the
        service must not die because its supervisor did not listen.
        """
        if self._address is None:
            return False
        data = "\n".join(fields).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX,
                                               socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(data, self._address)
            except OSError:
                return False
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text.splitlines()[0] if text else ''}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """Seconds between keep-alives (half of ``WATCHDOG_USEC``), or None when not requested.

    None also when ``WATCHDOG_PID`` names another process (the watchdog is someone else's),
    and for a missing, malformed or non-positive ``WATCHDOG_USEC``.
    """
    env = os.environ if env is None else env
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    return usec / 2e6


class Watchdog:
    """Feeds systemd's watchdog while, and only while, the cycle makes progress.

    Wiring: ``wd = Watchdog(notifier)``; the cycle's sink calls ``wd.kick(k)`` once per cycle
    (``on_cycle``); ``wd.start()`` after READY; ``wd.stop()`` at shut-down. ``interval``
    defaults to :func:`watchdog_interval` (None: no watchdog requested, ``start`` does nothing).
    """

    def __init__(self, notifier: Notifier, interval: float | None = None) -> None:
        self._notifier = notifier
        self.interval = watchdog_interval() if interval is None else interval
        if self.interval is not None and not self.interval > 0:
            raise ValueError(f"watchdog interval must be > 0 s, got {self.interval}")
        self._count = 0          # written by the cycle thread only
        self._sent_count = 0     # read/written by the feeder only
        self.sent = 0            # keep-alives sent (for status and tests)
        self.skipped = 0         # intervals without progress: the loop looked hung
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def kick(self, count: int) -> None:
        """Record the cycle's progress. Cycle thread, O(1): one store, no lock, no I/O."""
        self._count = count

    def feed_once(self) -> bool:
        """Send WATCHDOG=1 if the count advanced since the last send; True if sent."""
        count = self._count  # a single read of an int attribute is atomic under the GIL
        if count == self._sent_count:
            self.skipped += 1
            return False
        self._sent_count = count
        if self._notifier.watchdog():
            self.sent += 1
        return True

    def _run(self) -> None:
        assert self.interval is not None
        while not self._stop.wait(self.interval):
            self.feed_once()

    def start(self) -> None:
        if self.interval is None or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
