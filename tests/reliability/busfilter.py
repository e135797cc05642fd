"""A bus filter between the drives (emulator) and the master: drops, bursts and corrupts frames.

Owns :class:`BusFilter`, two threads that forward every frame between two python-can buses
(``drives`` side and ``master`` side), and :class:`UdpBridge`, the same between two
udp_multicast groups datagram by datagram. On the way from the drives to the master either
loses or damages a chosen share of one kind of frame (TPDO1 by default, 0x180 + node). It is
the only place the campaign touches frames: neither end knows it is there, so the master sees
what a noisy real bus would give it. BusFilter works on any python-can interface (two
``virtual`` channels in one process, in the tests); UdpBridge on two ``udp_multicast`` groups
inside a private network namespace. Must not import gimbal_rt or drive_emulator.

Run as a process (``python -m tests.reliability.busfilter --drives GROUP:PORT --master
GROUP:PORT``, inside the private namespace) it bridges two udp_multicast groups (UdpBridge) and
takes its faults as JSON lines on stdin: ``{"set": {"drop": 0.05, "match": "tpdo1"}}``
replaces the configuration (``match``: ``tpdo1`` | ``heartbeat`` | ``drives``, every frame of
the drives), every line is answered with the counters of the settings until then (one JSON
line; a ``set`` starts new counters); end of input stops it. A udp_multicast socket receives
its own datagrams, so the filter forgets the echo of every frame it forwarded (BusFilter
``suppress_echo``; UdpBridge always): without it each frame would bounce between the groups.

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
from typing import Any, Generic, Self, TypeVar

import can
import msgpack
from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message

__all__ = ["FilterConfig", "FilterStats", "BusFilter", "UdpBridge", "is_tpdo1", "is_heartbeat",
           "MATCHERS", "config_from_json", "main"]


E = TypeVar("E")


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


class _Bridge(Generic[E]):
    """The faults and the two forwarding threads (one a direction) of a filter between two
    endpoints of type ``E``; a subclass says how one frame is forwarded (``_pump``)."""

    def __init__(self, drives: E, master: E, config: FilterConfig) -> None:
        self.drives, self.master, self.config = drives, master, config
        self.stats = FilterStats()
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

    def _pump(self, src: E, dst: E, up: bool) -> None:
        raise NotImplementedError

    def _count(self, up: bool) -> None:
        if up:
            self.stats.forwarded_up += 1
        else:
            self.stats.forwarded_down += 1

    def start(self) -> Self:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class BusFilter(_Bridge[can.BusABC]):
    """Forwards frames between two python-can buses of any interface, applying ``config``."""

    def __init__(self, drives: can.BusABC, master: can.BusABC, config: FilterConfig,
                 suppress_echo: bool = False) -> None:
        super().__init__(drives, master, config)
        self.suppress_echo = suppress_echo
        # frames forwarded to a bus whose echo is still to come back on it, per bus
        self._echo: dict[int, collections.Counter[tuple[int, bytes]]] = {
            id(drives): collections.Counter(), id(master): collections.Counter()}
        self._echo_lock = threading.Lock()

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
            self._count(up)


class UdpBridge(_Bridge[GeneralPurposeUdpMulticastBus]):
    """The filter between two udp_multicast groups, datagram by datagram, on python-can's own
    transport of that interface (``GeneralPurposeUdpMulticastBus``, and its message packing for
    a frame it damages). A frame whose id the faults do not match is forwarded as the bytes it
    came in, without being made a ``can.Message`` and packed again; a datagram the bridge sent
    comes back to it on that group and is known by its bytes. Why not :class:`BusFilter` on
    two ``udp_multicast`` buses: it runs SCHED_FIFO beside the drives' emulator on the CPUs the
    cycle does not use, and there it cost twice the emulator (61 % of a CPU on a host 1.5-2.8 x
    slower than calm; python-can's ``recv`` of one frame 13-21 us, against 4-6 us for the
    datagram alone). Together the two reached the kernel's real-time share (95 % of a CPU a
    second; once it is used up, both wait out the second's last 50 ms), and the master saw
    50 TPDO1 missing in a row. This bridge, on a host 1.8-2.3 x slower than calm: 36-40 %
    against the emulator's 35-39 % (two-thread python-can bridge: 61-72 % against 25-31 %)."""

    def __init__(self, drives: tuple[str, int], master: tuple[str, int],
                 config: FilterConfig) -> None:
        super().__init__(GeneralPurposeUdpMulticastBus(*drives, hop_limit=1),
                         GeneralPurposeUdpMulticastBus(*master, hop_limit=1), config)
        # datagrams sent to an endpoint's group whose echo is still to come back to it
        self._echo: dict[int, collections.Counter[bytes]] = {
            id(self.drives): collections.Counter(), id(self.master): collections.Counter()}
        self._echo_lock = threading.Lock()

    def _pump(self, src: GeneralPurposeUdpMulticastBus, dst: GeneralPurposeUdpMulticastBus,
              up: bool) -> None:
        mine, theirs = self._echo[id(src)], self._echo[id(dst)]
        while not self._stop.is_set():
            got = src.recv(0.05)
            if got is None:
                continue
            data = got[0]
            with self._echo_lock:
                if mine[data] > 0:
                    mine[data] -= 1
                    continue
            if up:
                fields = msgpack.unpackb(data, raw=False)
                if self.config.match(fields["arbitration_id"]):
                    msg = can.Message(check=True, **fields)
                    out = self.decide(msg)
                    if out is None:
                        continue
                    if out is not msg:
                        data = pack_message(out)
            with self._echo_lock:
                theirs[data] += 1
            try:
                dst.send(data)
            except can.CanError:
                continue  # as BusFilter
            self._count(up)

    def shutdown(self) -> None:
        self.drives.shutdown()
        self.master.shutdown()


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
    f = UdpBridge(a.drives, a.master, FilterConfig())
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
        f.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
