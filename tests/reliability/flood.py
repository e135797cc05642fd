"""Goal flood over zenoh: valid goals put on gimbal/<id>/goal at a fixed rate (10,000/s).

Owns :func:`flood` and its command line. Run it as its own process (it must not share the GIL
with the service it floods): ``python -m tests.reliability.flood --connect
tcp/127.0.0.1:7447 --key gimbal/g1/goal --rate 10000 --duration 10``. Pacing: absolute
deadlines every millisecond, rate/1000 puts each (no drift, no catch-up storm after a stall:
a deadline missed by more than 10 ms is skipped and counted). Every goal carries an id
``flood-<n>`` so the service's event log can be matched against what was sent. Loopback
endpoints only and multicast scouting off, like every zenoh session of the project.

``--gate``: flood only while the last line read on stdin was ``on`` (``off`` pauses, end of
input ends the run), each change answered with a line ``on`` / ``off`` on stdout once the
flood has started or stopped: one process (its start-up out of the way) floods the windows a
benchmark chooses (tests/bench/rt_service.py). The rate is then over the time flooding.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import zenoh

__all__ = ["FloodResult", "flood", "main"]


@dataclass(frozen=True)
class FloodResult:
    sent: int
    seconds: float
    skipped_ms: int  # 1 ms slots given up after a stall of this process

    @property
    def rate(self) -> float:
        return self.sent / self.seconds if self.seconds > 0 else 0.0


def client_config(endpoint: str) -> zenoh.Config:
    if not endpoint.startswith(("tcp/127.", "tcp/[::1]", "tcp/localhost")):
        raise ValueError(f"the flood only goes to loopback endpoints, got {endpoint!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


class Gate:
    """On/off from stdin lines (see the module docstring); ``closed`` at the end of input."""

    def __init__(self, lines: Callable[[], str]) -> None:
        self.on = threading.Event()
        self.closed = threading.Event()
        self._lines = lines
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while line := self._lines():
            word = line.strip()
            if word == "on":
                self.on.set()
            elif word == "off":
                self.on.clear()
        self.closed.set()
        self.on.set()  # wake the flood loop, which then ends


def flood(session: zenoh.Session, key: str, rate: float, duration: float,
          goal: dict[str, object] | None = None, gate: Gate | None = None,
          say: Callable[[str], None] | None = None) -> FloodResult:
    """``rate`` puts/s for ``duration`` s; with a ``gate``, only while it is on (``say`` is
    told ``on`` / ``off`` at each change), until it closes or ``duration`` is over."""
    if not 0 < rate <= 100_000 or not 0 < duration <= 3600:
        raise ValueError(f"rate must be in (0, 1e5] /s and duration in (0, 3600] s, "
                         f"got {rate}, {duration}")
    base = dict(goal or {"target": [1.0, 1.0, 0.0], "tilt": 0.0, "arrive": 5.0, "queue": False})
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
    per_ms = rate / 1000.0
    sent, skipped, owed = 0, 0, 0.0
    t0 = time.monotonic()
    deadline = t0
    end = t0 + duration
    paused = 0.0  # s the gate was off
    try:
        while deadline < end:
            if gate is not None and gate.closed.is_set():
                break
            if gate is not None and not gate.on.is_set():
                if say is not None:
                    say("off")
                p0 = time.monotonic()
                on = gate.on.wait(max(0.0, end - p0))
                deadline = time.monotonic()  # no catch-up for the pause
                paused += deadline - p0
                if not on or gate.closed.is_set():
                    break  # the duration is over, or the input ended
                if say is not None:
                    say("on")
            deadline += 1e-3
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
            elif now - deadline > 10e-3:
                skipped += 1
                continue
            owed += per_ms
            while owed >= 1.0:
                base["id"] = f"flood-{sent}"
                pub.put(json.dumps(base))
                sent += 1
                owed -= 1.0
    finally:
        pub.undeclare()
    return FloodResult(sent, time.monotonic() - t0 - paused, skipped)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reliability.flood", description=__doc__)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--key", default="gimbal/g1/goal")
    p.add_argument("--rate", type=float, default=10_000.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--gate", action="store_true",
                   help="flood only while stdin last said 'on' (see above)")
    a = p.parse_args(argv)

    def say(word: str) -> None:
        print(word, flush=True)
    try:
        cfg = client_config(a.connect)
        with zenoh.open(cfg) as session:
            gate = Gate(sys.stdin.readline) if a.gate else None
            r = flood(session, a.key, a.rate, a.duration, gate=gate, say=say)
    except (ValueError, zenoh.ZError) as exc:
        print(f"flood: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"sent": r.sent, "seconds": round(r.seconds, 3), "rate": round(r.rate),
                      "skipped_ms": r.skipped_ms}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
