"""Goal flood over zenoh: valid goals put on gimbal/<id>/goal at a fixed rate (10,000/s).

Owns :func:`flood` and its command line. Run it as its own process (it must not share the GIL
with the service it floods): ``python -m tests.reliability.flood --connect
tcp/127.0.0.1:7447 --key gimbal/g1/goal --rate 10000 --duration 10``. Pacing: absolute
deadlines every millisecond, rate/1000 puts each (no drift, no catch-up storm after a stall:
a deadline missed by more than 10 ms is skipped and counted). Every goal carries an id
``flood-<n>`` so the service's event log can be matched against what was sent. Loopback
endpoints only and multicast scouting off, like every zenoh session of the project.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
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


def flood(session: zenoh.Session, key: str, rate: float, duration: float,
          goal: dict[str, object] | None = None) -> FloodResult:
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
    try:
        while deadline < end:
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
    return FloodResult(sent, time.monotonic() - t0, skipped)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reliability.flood", description=__doc__)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--key", default="gimbal/g1/goal")
    p.add_argument("--rate", type=float, default=10_000.0)
    p.add_argument("--duration", type=float, default=10.0)
    a = p.parse_args(argv)
    try:
        cfg = client_config(a.connect)
        with zenoh.open(cfg) as session:
            r = flood(session, a.key, a.rate, a.duration)
    except (ValueError, zenoh.ZError) as exc:
        print(f"flood: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"sent": r.sent, "seconds": round(r.seconds, 3), "rate": round(r.rate),
                      "skipped_ms": r.skipped_ms}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
