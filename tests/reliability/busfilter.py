"""A bus filter between the drives (emulator) and the master: drops, bursts and corrupts frames.

Owns :class:`BusFilter`, a thread that forwards every frame between two python-can buses
(``drives`` side and ``master`` side) and, on the way from the drives to the master, loses or
damages a chosen share of one kind of frame (TPDO1 by default, 0x180 + node). It is the only
place the campaign touches frames: neither end knows it is there, so the master sees what a
noisy real bus would give it. Works on any python-can interface: two ``virtual`` channels in
one process, or two ``udp_multicast`` groups inside a private network namespace. Must not import
gimbal_rt or drive_emulator.

Run as a process (``python -m tests.reliability.busfilter --drives GROUP:PORT --master
GROUP:PORT``, inside the private namespace) it bridges two udp_multicast buses and takes its
faults as JSON lines on stdin: ``{"set": {"drop": 0.05, "match": "tpdo1"}}`` replaces the
configuration (``match``: ``tpdo1`` | ``heartbeat`` | ``drives``, every frame of the drives),
every line is answered with the counters of the settings until then (one JSON line; a
``set`` starts new counters); end of input stops it. A
udp_multicast socket receives its own datagrams, so the filter forgets the echo of every frame
it forwarded (``suppress_echo``): without it each frame would bounce between the two groups.

Faults (all seeded, decided per matching frame):
- ``drop``: probability that a frame is lost;
- ``burst``: every ``burst_every`` matching frames, the next ``burst_len`` are all lost;
- ``corrupt``: probability that one payload byte is replaced by a random one (length and id
  kept: a CAN CRC error would have dropped the frame, so this is the bad-sensor/firmware case).
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

__all__ = ["FilterConfig", "FilterStats", "BusFilter", "is_tpdo1", "is_heartbeat", "MATCHERS",
           "config_from_json", "main"]


def is_tpdo1(can_id: int) -> bool:
    """TPDO1 of nodes 1..127 (docs/design.md "CAN": 0x180 + node id)."""
    return 0x181 <= can_id <= 0x1FF


def is_heartbeat(can_id: int) -> bool:
    """NMT error control (heartbeat) of nodes 1..127 (CiA 301: 0x700 + node id)."""
    return 0x701 <= can_id <= 0x77F


def _any(can_id: int) -> bool:
    return True


MATCHERS: dict[str, Callable[[int], bool]] = {"tpdo1": is_tpdo1, "heartbeat": is_heartbeat,
                                               "drives": _any}


@dataclass(frozen=True)
class FilterConfig:
    drop: float = 0.0
    burst_every: int = 0       # 0: no bursts
    burst_len: int = 0
    corrupt: float = 0.0
    seed: int = 1
    match: Callable[[int], bool] = is_tpdo1

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {v}")
        if self.burst_every < 0 or self.burst_len < 0:
            raise ValueError("burst_every and burst_len must be >= 0")
        if self.burst_every and not 0 < self.burst_len < self.burst_every:
            raise ValueError(f"burst_len must be in 1..burst_every-1, got {self.burst_len}")


@dataclass
class FilterStats:
    forwarded_up: int = 0      # drives -> master
    forwarded_down: int = 0    # master -> drives
    matched: int = 0
    dropped: int = 0
    burst_dropped: int = 0
    corrupted: int = 0
    longest_gap: int = 0       # most consecutive matching frames lost, per id
    _gap: dict[int, int] = field(default_factory=dict)

    def lost(self, can_id: int) -> None:
        g = self._gap.get(can_id, 0) + 1
        self._gap[can_id] = g
        self.longest_gap = max(self.longest_gap, g)

    def passed(self, can_id: int) -> None:
        self._gap[can_id] = 0

    def as_dict(self) -> dict[str, int]:
        return {k: v for k, v in vars(self).items() if not k.startswith("_")}


class BusFilter:
    """Forwards frames between ``drives`` and ``master`` in two threads, applying ``config``."""

    def __init__(self, drives: can.BusABC, master: can.BusABC, config: FilterConfig,
                 suppress_echo: bool = False) -> None:
        self.drives, self.master, self.config = drives, master, config
        self.stats = FilterStats()
        self.suppress_echo = suppress_echo
        # frames forwarded to a bus whose echo is still to come back on it, per bus
        self._echo: dict[int, collections.Counter[tuple[int, bytes]]] = {
            id(drives): collections.Counter(), id(master): collections.Counter()}
        self._echo_lock = threading.Lock()
        self._rng = random.Random(config.seed)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._pump, args=(drives, master, True), daemon=True,
                             name="busfilter-up"),
            threading.Thread(target=self._pump, args=(master, drives, False), daemon=True,
                             name="busfilter-down"),
        ]

    def decide(self, msg: can.Message) -> can.Message | None:
        """The frame to forward upwards (possibly damaged), or None when it is lost."""
        cfg, st = self.config, self.stats
        if not cfg.match(msg.arbitration_id):
            return msg
        st.matched += 1
        phase = (st.matched - 1) % cfg.burst_every if cfg.burst_every else -1
        if cfg.burst_every and phase >= cfg.burst_every - cfg.burst_len:
            st.burst_dropped += 1
            st.lost(msg.arbitration_id)
            return None
        if cfg.drop and self._rng.random() < cfg.drop:
            st.dropped += 1
            st.lost(msg.arbitration_id)
            return None
        st.passed(msg.arbitration_id)
        if cfg.corrupt and msg.dlc and self._rng.random() < cfg.corrupt:
            data = bytearray(msg.data)
            i = self._rng.randrange(len(data))
            data[i] = (data[i] + self._rng.randrange(1, 256)) & 0xFF  # always a different byte
            st.corrupted += 1
            return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                               is_extended_id=msg.is_extended_id, timestamp=msg.timestamp)
        return msg

    def configure(self, config: FilterConfig) -> None:
        """Replace the faults (one reference store: the pump sees either the old or the new)."""
        self._rng = random.Random(config.seed)
        self.config = config

    def _is_echo(self, bus: can.BusABC, msg: can.Message) -> bool:
        key = (msg.arbitration_id, bytes(msg.data))
        with self._echo_lock:
            pending = self._echo[id(bus)]
            if pending[key] > 0:
                pending[key] -= 1
                return True
        return False

    def _pump(self, src: can.BusABC, dst: can.BusABC, up: bool) -> None:
        while not self._stop.is_set():
            msg = src.recv(timeout=0.05)
            if msg is None:
                continue
            if self.suppress_echo and self._is_echo(src, msg):
                continue
            out = self.decide(msg) if up else msg
            if out is None:
                continue
            if self.suppress_echo:
                with self._echo_lock:
                    self._echo[id(dst)][(out.arbitration_id, bytes(out.data))] += 1
            try:
                dst.send(out)
            except can.CanError:
                continue  # a full queue on the far side is the far side's loss, not ours
            if up:
                self.stats.forwarded_up += 1
            else:
                self.stats.forwarded_down += 1

    def start(self) -> BusFilter:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> BusFilter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def config_from_json(obj: Any) -> FilterConfig:
    """A FilterConfig from a JSON object (``match`` by name, see :data:`MATCHERS`)."""
    if not isinstance(obj, dict):
        raise ValueError(f"expected a JSON object, got {obj!r}")
    kw = dict(obj)
    match = kw.pop("match", "tpdo1")
    if match not in MATCHERS:
        raise ValueError(f"match must be one of {', '.join(MATCHERS)}, got {match!r}")
    unknown = sorted(set(kw) - {"drop", "burst_every", "burst_len", "corrupt", "seed"})
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown filter setting")
    return FilterConfig(match=MATCHERS[match], **kw)


def _group(text: str) -> tuple[str, int]:
    group, _, port = text.rpartition(":")
    if not group or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected GROUP:PORT, got {text!r}")
    return group, int(port)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reliability.busfilter",
                                description="bridge two udp_multicast buses, faults on stdin")
    p.add_argument("--drives", type=_group, required=True, help="GROUP:PORT of the drives")
    p.add_argument("--master", type=_group, required=True, help="GROUP:PORT of the master")
    a = p.parse_args(argv)
    from protocol.bus import in_private_netns

    if not in_private_netns():
        print("busfilter: error: udp_multicast only inside a private network namespace",
              file=sys.stderr)
        return 2
    buses = [can.Bus(interface="udp_multicast", channel=g, port=port, fd=False)
             for g, port in (a.drives, a.master)]
    f = BusFilter(buses[0], buses[1], FilterConfig(), suppress_echo=True)
    f.start()
    print(json.dumps({"ready": True}), flush=True)
    try:
        for line in sys.stdin:
            try:
                cmd = json.loads(line)
                stats = f.stats.as_dict()  # the counters of the settings until now
                if "set" in cmd:
                    f.configure(config_from_json(cmd["set"]))
                    f.stats = FilterStats()
                print(json.dumps({"stats": stats}), flush=True)
            except (ValueError, TypeError) as exc:
                print(json.dumps({"error": str(exc)}), flush=True)
    finally:
        f.stop()
        for bus in buses:
            bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
