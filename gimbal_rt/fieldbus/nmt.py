"""NMT boot of the nodes and the boot-ups seen after it: the one-master listen, the reset, the
boot-up wait, the duplicate nodes, and the judgement of a later boot-up (restart or spoof).

Owns :func:`no_other_master`, :func:`boot`, :func:`check_duplicates` and :class:`BootWatch`
(the nodes booted, the boot-ups and stray SDO answers counted during start-up, a boot-up not
yet judged, the nodes taken for restarted, and the frames that contradict a boot-up or the
node's PDOs: ``spoofed_boot``, ``hb_contradiction``). Must not configure a node (the
coordinator does, through the SDO client) nor latch a cause (a restart is the coordinator's).

One master per bus: before it sends anything the master listens (OTHER_MASTER_LISTEN_S, at
least 3 cycles) for frames only a master sends and refuses to start naming them. A boot-up
after start-up is a restart only if the node then falls silent (a TPDO1 or an operational
heartbeat after it: a spoofed or glitched frame, counted, no stop); a heartbeat that
contradicts the node's PDOs is counted.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from gimbal_rt.fieldbus.link import Link
from gimbal_rt.fieldbus.sdo import MasterError
from protocol.cia301 import HEARTBEAT, NMT, SDO_RX, SYNC, NmtCommand
from protocol.eds import Dictionary
from protocol.pdo import RPDO_COMM

__all__ = ["BOOT_WINDOW", "OTHER_MASTER_LISTEN_S", "BootWatch", "boot", "check_duplicates",
           "no_other_master"]

#: SYNC intervals after a boot-up's own in which a TPDO1 or an operational heartbeat of the
#: node shows it did not restart (a real restart is pre-operational: no TPDO, heartbeat 0x7F).
BOOT_WINDOW = 2
#: s listened before the NMT reset for another master's frames (at least 3 SYNC periods)
OTHER_MASTER_LISTEN_S = 0.05


class BootWatch:
    """Boot-ups and NMT states per node (index i = position in ``nodes``)."""

    def __init__(self, n: int) -> None:
        self.booted: set[int] = set()
        self.boots = [0] * n  # boot-ups counted during start-up (duplicates)
        self.stray_sdo = [0] * n  # SDO answers nobody waited for (duplicates)
        self.boot_k = [-1] * n  # SYNC interval of a boot-up not yet judged (-1: none)
        self.rebooted: set[int] = set()  # nodes taken for restarted (enable() re-configures)
        self.spoofed_boot = [0] * n  # boot-ups of a node that went on sending (not restarts)
        self.hb_contradiction = [0] * n  # heartbeats saying other than the node's PDOs do

    def on_boot(self, node: int, i: int, k: int, judge: bool) -> None:
        self.booted.add(node)
        self.boots[i] += 1
        if judge and self.boot_k[i] < 0:
            # judged by what the node does next (the coordinator's _check): a restarted
            # drive falls silent
            self.boot_k[i] = k

    def alive(self, i: int) -> None:
        """Node ``i`` went on sending after a boot-up (if one is being judged): no restart."""
        if self.boot_k[i] >= 0:
            self.boot_k[i] = -1
            self.spoofed_boot[i] += 1

    def on_state(self, i: int, nmt: int, k: int, rx_k: int) -> None:
        """A heartbeat's NMT state (not a boot-up) while the master runs the node."""
        if nmt == 0x05:  # operational
            self.alive(i)  # after a boot-up: it did not restart
        elif nmt not in (0x04, 0x7F) or (rx_k >= 0 and k - rx_k <= 1):
            # not a state, or stopped / pre-operational while its TPDO1s flow
            self.hb_contradiction[i] += 1


def no_other_master(link: Link, nodes: Sequence[int], dictionaries: dict[int, Dictionary],
                    cycle: float) -> None:
    """Before this master sends anything: listen max(3 SYNC periods, OTHER_MASTER_LISTEN_S)
    for frames only a master sends (NMT, SYNC, SDO requests and RPDOs to our nodes, the
    RPDO ids from the EDS); every one heard is someone else's (nothing of ours to echo
    yet). MasterError naming what was heard: a second master's NMT reset would quick-stop
    the drives the first one controls."""
    names: dict[int, str] = {NMT: "NMT", SYNC: "SYNC"}
    for node in nodes:
        d = dictionaries[node]
        names[SDO_RX + node] = f"SDO request to node {node}"
        for comm in (RPDO_COMM, RPDO_COMM + 1):
            try:
                cob = int(d.default(comm, 1)) & 0x7FF
            except (KeyError, TypeError, ValueError):
                continue
            names[cob] = f"RPDO to node {node}"
    heard: dict[int, int] = {}
    seconds = max(3.0 * cycle, OTHER_MASTER_LISTEN_S)
    lockstep = link.pump is not None
    end = time.monotonic() + seconds
    while True:  # lockstep: what is on the bus now (the pump is the drives', not others')
        left = 0.0 if lockstep else end - time.monotonic()
        msg = link.bus.recv(left if left > 0.0 else 0.0)
        if msg is None:
            if lockstep or time.monotonic() >= end:
                break
            continue
        cob = msg.arbitration_id
        if (not msg.is_error_frame and not msg.is_remote_frame and not msg.is_extended_id
                and cob in names):
            heard[cob] = heard.get(cob, 0) + 1
    if heard:
        ms = round(seconds * 1e3)
        parts = [f"{names[c]} seen (0x{c:03X}, {n} frame{'s' if n != 1 else ''} in {ms} ms)"
                 for c, n in sorted(heard.items(),  # NMT and SYNC first: a master's own
                                    key=lambda x: (x[0] > SYNC, -x[1], x[0]))[:3]]
        raise MasterError("another master on the bus: " + "; ".join(parts))


def boot(link: Link, nodes: Sequence[int], watch: BootWatch, timeout: float,
         dup_window: float) -> None:
    """NMT reset communication; every node must send exactly one boot-up.

    A drive that powers up while the reset goes out sends two (its power-on boot-up, then
    the reset's), as two devices on one node id do: seen twice, the reset is sent once
    more, and only a second count above one is a duplicate node (the drive emulator
    started beside the service, as systemd starts them, tripped the first count)."""
    _boot_once(link, nodes, watch, timeout, dup_window)
    if any(c > 1 for c in watch.boots):
        _boot_once(link, nodes, watch, timeout, dup_window)
    check_duplicates(link, nodes, watch, dup_window, "boot", "boot-up",
                     "boot-ups for one NMT reset communication", watch.boots, 1)


def _boot_once(link: Link, nodes: Sequence[int], watch: BootWatch, timeout: float,
               dup_window: float) -> None:
    # Frames from before (a boot-up at the drives' power-on, a previous run) are not ours.
    while link.bus.recv(0.0) is not None:
        pass
    for i in range(len(nodes)):
        watch.boots[i] = 0
        watch.stray_sdo[i] = 0
    watch.booted.clear()
    link.send(NMT, bytes((NmtCommand.RESET_COMMUNICATION, 0)))
    if link.pump is not None:
        link.drain()
    else:
        end = time.monotonic() + timeout
        while not watch.booted >= set(nodes) and (left := end - time.monotonic()) > 0:
            msg = link.recv(left)
            if msg is not None:
                link.handle(msg)
        link.listen(dup_window)  # a second device answering as one of ours
    missing = [n for n in nodes if n not in watch.booted]
    if missing:
        wait = "lockstep: nothing answered" if link.pump is not None else \
            f"within {timeout:g} s"
        raise MasterError(
            f"node {missing[0]}, boot, 0x{HEARTBEAT + missing[0]:03X} boot-up: none {wait} "
            f"after NMT reset communication (missing: {', '.join(map(str, missing))}; "
            f"is the drive powered, on this bus, with this node id?)")


def check_duplicates(link: Link, nodes: Sequence[int], watch: BootWatch, dup_window: float,
                     step: str, obj: str, what: str, counts: list[int] | None = None,
                     expected: int = 0) -> None:
    """MasterError if a node answered more than ``expected`` times (``counts``; None: listen
    ``dup_window`` for SDO answers nobody waited for)."""
    if counts is None:
        link.listen(dup_window)
        counts = watch.stray_sdo
    for i, node in enumerate(nodes):
        if counts[i] > expected:
            raise MasterError(f"node {node}, {step}, {obj}: {counts[i] + (expected == 0)} "
                              f"{what}: two devices answer as node {node}")
