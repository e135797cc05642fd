"""A minimal CiA-402 master for the service: boots the drives, configures them, runs the cycle.

Owns the master side of the bus contract (DESIGN.md "CAN"): NMT boot of the nodes, a small
expedited SDO client, reading the scaling (0x6076, 0x608F, 0x6090, 0x6091) at start-up and
never assuming it, mapping the PDOs from the EDS (RPDO1, TPDO1, TPDO2 as the EDS defines them),
mode CST, the walk to OPERATION ENABLED, then per cycle: SYNC out, the TPDO1s in (positions
and velocities in SI), the RPDOs out (torques in SI converted to per mille). It prints the bus
load of the configured cycle at start-up.

Must not import ``drive_emulator``: the master cannot tell an emulated drive from a real one.
Lockstep: give ``pump`` (e.g. an embedded emulator's ``poll``) and every wait becomes "let the
other side run, then look": deterministic, no sleeps, in one thread. Without ``pump`` the
master waits on the bus in real time, up to its timeouts.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np
from numpy.typing import NDArray

from protocol.bus import BusConfig, open_bus
from protocol.busload import BusLoad, bus_load, format_load, pdo_frame_rates
from protocol.cia301 import (
    ABORT_TEXT,
    COB_INVALID,
    EMCY,
    HEARTBEAT,
    NMT,
    SDO_RX,
    SDO_TX,
    SYNC,
    Abort,
    NmtCommand,
)
from protocol.cia402 import Command, Mode, State, command_word, decode_state, path_to
from protocol.eds import Dictionary, load_dictionary
from protocol.pdo import (
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    PdoLayout,
    compile_codec,
    layout_from_dictionary,
)
from protocol.scaling import Scaling

__all__ = ["MasterConfig", "MasterError", "Cia402Master", "DriveFault"]

log = logging.getLogger(__name__)
_EMCY = struct.Struct("<HB5s")


class MasterError(RuntimeError):
    """The drives could not be brought up or answered wrongly; the message says which and why."""


@dataclass(frozen=True)
class MasterConfig:
    bus: BusConfig = BusConfig()
    nodes: tuple[int, ...] = (1, 2, 3)
    cycle: float = 1e-3  # s between SYNCs
    heartbeat_ms: int = 100  # drives' heartbeat producer time
    rpdo_deadline_ms: int = 0  # drives fault when RPDOs stop for this long (0: off)
    timeout: float = 0.5  # s, real-time waits (SDO answer, boot-up, TPDO1 in a cycle)
    enable_cycles: int = 50  # cycles allowed for the walk to OPERATION ENABLED

    def __post_init__(self) -> None:
        if not self.nodes or not all(1 <= n <= 127 for n in self.nodes):
            raise ValueError(f"fieldbus.nodes: node ids 1..127, got {self.nodes!r}")
        if not 1e-4 <= self.cycle <= 0.1:
            raise ValueError(f"fieldbus.cycle: expected 0.0001..0.1 s, got {self.cycle!r}")
        if not 0 <= self.heartbeat_ms <= 65535 or not 0 <= self.rpdo_deadline_ms <= 65535:
            raise ValueError("fieldbus.heartbeat_ms / rpdo_deadline_ms: expected 0..65535 ms")
        if not self.timeout > 0:
            raise ValueError(f"fieldbus.timeout: expected > 0 s, got {self.timeout!r}")


@dataclass(frozen=True)
class DriveFault:
    node: int
    code: int  # EMCY code (0: error reset)
    register: int
    data: bytes


class Cia402Master:
    """The master of ``config.nodes`` (node id = axis) on ``bus`` (opened from config if None)."""

    def __init__(self, config: MasterConfig | None = None, bus: can.BusABC | None = None,
                 pump: Callable[[], object] | None = None,
                 report: Callable[[str], None] | None = print) -> None:
        self.config = cfg = config if config is not None else MasterConfig()
        self.bus = bus if bus is not None else open_bus(cfg.bus)
        self._own_bus = bus is None
        self._pump = pump
        self._report = report
        self.nodes = cfg.nodes
        self._index = {n: i for i, n in enumerate(cfg.nodes)}
        self.dictionaries: dict[int, Dictionary] = {n: load_dictionary(n) for n in cfg.nodes}
        self.scaling: dict[int, Scaling] = {}
        self.statusword = [0] * len(cfg.nodes)
        self.torque_actual = [0] * len(cfg.nodes)
        self.faults: list[DriveFault] = []
        self.booted: set[int] = set()
        self.q = [0.0] * len(cfg.nodes)
        self.qd = [0.0] * len(cfg.nodes)
        self.fresh = [False] * len(cfg.nodes)  # TPDO1 of this cycle received
        self.missed = 0  # TPDO1s that did not arrive in their cycle
        self.load: BusLoad | None = None
        self._sync = can.Message(arbitration_id=SYNC, data=b"", is_extended_id=False)
        self._rpdo = [can.Message(arbitration_id=0x200 + n, data=bytearray(4),
                                  is_extended_id=False) for n in cfg.nodes]
        self._rpdo_st = struct.Struct("<Hh")
        self._tpdo1: dict[int, tuple[int, struct.Struct]] = {}
        self._tpdo2: dict[int, tuple[int, struct.Struct]] = {}
        self._pos_f = [0.0] * len(cfg.nodes)
        self._vel_f = [0.0] * len(cfg.nodes)
        self._nm_per = [0.0] * len(cfg.nodes)
        self._cw = [0] * len(cfg.nodes)  # controlword each RPDO1 carries

    def close(self) -> None:
        if self._own_bus:
            self.bus.shutdown()

    # ------------------------------------------------------------------ frames
    def _send(self, cob: int, data: bytes | bytearray) -> None:
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _handle(self, msg: can.Message) -> None:
        """Bookkeeping of every frame the master sees (TPDOs, EMCY, boot-up)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        t1 = self._tpdo1.get(cob)
        if t1 is not None:
            i, st = t1
            if len(msg.data) >= st.size:
                pos, vel = st.unpack_from(msg.data)
                self.q[i] = pos * self._pos_f[i]
                self.qd[i] = vel * self._vel_f[i]
                self.fresh[i] = True
            return
        t2 = self._tpdo2.get(cob)
        if t2 is not None:
            i, st = t2
            if len(msg.data) >= st.size:
                self.statusword[i], self.torque_actual[i] = st.unpack_from(msg.data)
            return
        node = cob & 0x7F
        if node in self._index:
            if cob - node == EMCY and len(msg.data) == 8:
                code, reg, data = _EMCY.unpack(msg.data)
                self.faults.append(DriveFault(node, code, reg, data))
                log.warning("fieldbus: node %d EMCY 0x%04X register 0x%02X", node, code, reg)
            elif cob - node == HEARTBEAT and bytes(msg.data) == b"\x00":
                self.booted.add(node)

    def _wait(self, pred: Callable[[can.Message], bool], what: str) -> can.Message:
        """The first frame matching ``pred`` (others are booked on the way); MasterError if none."""
        if self._pump is not None:
            self._pump()
            while (msg := self.bus.recv(0.0)) is not None:
                if pred(msg):
                    return msg
                self._handle(msg)
            raise MasterError(f"no {what} (lockstep: the drives did not answer)")
        end = time.monotonic() + self.config.timeout
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                break
            if pred(msg):
                return msg
            self._handle(msg)
        raise MasterError(f"no {what} within {self.config.timeout} s")

    def _drain(self) -> None:
        if self._pump is not None:
            self._pump()
        while (msg := self.bus.recv(0.0)) is not None:
            self._handle(msg)

    # ------------------------------------------------------------------ SDO client
    def sdo_read(self, node: int, index: int, sub: int) -> int:
        entry = self.dictionaries[node].entry(index, sub)
        self._send(SDO_RX + node, bytes((0x40,)) + struct.pack("<HB", index, sub) + bytes(4))
        r = self._wait(lambda m: m.arbitration_id == SDO_TX + node and len(m.data) == 8,
                       f"SDO answer from node {node} for 0x{index:04X}:{sub:02X}")
        self._check(node, index, sub, r.data)
        if r.data[0] & 0xE3 != 0x43:
            raise MasterError(f"node {node} 0x{index:04X}:{sub:02X}: not an expedited upload")
        size = 4 - ((r.data[0] >> 2) & 3)
        value = entry.dtype.decode(bytes(r.data[4:4 + size]))
        if not isinstance(value, int):
            raise MasterError(f"node {node} 0x{index:04X}:{sub:02X} is not an integer")
        return value

    def sdo_write(self, node: int, index: int, sub: int, value: int) -> None:
        entry = self.dictionaries[node].entry(index, sub)
        data = entry.dtype.encode(value)
        cs = 0x23 | (4 - len(data)) << 2
        self._send(SDO_RX + node, bytes((cs,)) + struct.pack("<HB", index, sub)
                   + data.ljust(4, b"\0"))
        r = self._wait(lambda m: m.arbitration_id == SDO_TX + node and len(m.data) == 8,
                       f"SDO answer from node {node} for 0x{index:04X}:{sub:02X}")
        self._check(node, index, sub, r.data)
        if r.data[0] != 0x60:
            raise MasterError(f"node {node} 0x{index:04X}:{sub:02X}: unexpected SDO answer")

    @staticmethod
    def _check(node: int, index: int, sub: int, data: bytes | bytearray) -> None:
        if data[0] == 0x80:
            code = struct.unpack_from("<I", data, 4)[0]
            try:
                text = ABORT_TEXT[Abort(code)]
            except ValueError:
                text = "unknown abort code"
            raise MasterError(f"node {node} refused 0x{index:04X}:{sub:02X}: "
                              f"SDO abort 0x{code:08X} ({text})")

    # ------------------------------------------------------------------ start-up
    def start(self) -> BusLoad:
        """Boot, configure, enable. Returns (and prints) the bus load of the cycle."""
        cfg = self.config
        self._send(NMT, bytes((NmtCommand.RESET_COMMUNICATION, 0)))
        end_cycles = 20
        for _ in range(end_cycles):
            self._drain()
            if self.booted >= set(self.nodes):
                break
            if self._pump is None:
                time.sleep(cfg.timeout / end_cycles)
        missing = sorted(set(self.nodes) - self.booted)
        if missing:
            raise MasterError(f"node(s) {missing} sent no boot-up after NMT reset communication")
        layouts: list[PdoLayout] = []
        for node in self.nodes:
            i = self._index[node]
            r = self.sdo_read
            sc = Scaling.from_objects(r(node, 0x6076, 0), (r(node, 0x608F, 1), r(node, 0x608F, 2)),
                                      (r(node, 0x6090, 1), r(node, 0x6090, 2)),
                                      (r(node, 0x6091, 1), r(node, 0x6091, 2)))
            self.scaling[node] = sc
            self._pos_f[i] = sc.rad_per_count
            self._vel_f[i] = sc.rad_s_per_unit
            self._nm_per[i] = 1e6 / sc.rated_torque_mnm
            self.sdo_write(node, 0x1006, 0, round(cfg.cycle * 1e6))
            self.sdo_write(node, 0x1017, 0, cfg.heartbeat_ms)
            layouts = self._map_pdos(node)
            self.sdo_write(node, 0x6060, 0, Mode.CST)
            if self.sdo_read(node, 0x6061, 0) != Mode.CST:
                raise MasterError(f"node {node} did not take mode 10 (CST)")
        self.load = bus_load(pdo_frame_rates(layouts, len(self.nodes), cfg.cycle,
                                             heartbeat_ms=cfg.heartbeat_ms), cfg.bus.bitrate)
        if self._report is not None:
            self._report(format_load(self.load, f"fieldbus bus load, {cfg.cycle * 1e3:g} ms cycle"))
        self._send(NMT, bytes((NmtCommand.START, 0)))
        self._enable()
        return self.load

    def _map_pdos(self, node: int) -> list[PdoLayout]:
        """Write RPDO1, TPDO1, TPDO2 as the EDS defines them (the CiA 301 procedure)."""
        d = self.dictionaries[node]
        out = []
        for receive, number in ((True, 1), (False, 1), (False, 2)):
            lay = layout_from_dictionary(d, receive, number)
            comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
            mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
            self.sdo_write(node, comm, 1, lay.cob_id | COB_INVALID)
            self.sdo_write(node, comm, 2, lay.transmission_type)
            if not receive:
                self.sdo_write(node, comm, 3, lay.inhibit_time)
                self.sdo_write(node, comm, 5, lay.event_timer)
            elif self.config.rpdo_deadline_ms:
                self.sdo_write(node, comm, 5, self.config.rpdo_deadline_ms)
            self.sdo_write(node, mapping, 0, 0)
            for k, obj in enumerate(lay.objects, start=1):
                self.sdo_write(node, mapping, k, obj.value)
            self.sdo_write(node, mapping, 0, len(lay.objects))
            self.sdo_write(node, comm, 1, lay.cob_id)
            st = compile_codec(lay.objects, d)
            i = self._index[node]
            if receive:
                if [o.index for o in lay.objects] != [0x6040, 0x6071]:
                    raise MasterError(f"node {node}: RPDO1 must map controlword + target torque")
                self._rpdo[i].arbitration_id = lay.cob_id
            elif number == 1:
                if [o.index for o in lay.objects] != [0x6064, 0x606C]:
                    raise MasterError(f"node {node}: TPDO1 must map position + velocity actual")
                self._tpdo1[lay.cob_id] = (i, st)
            else:
                self._tpdo2[lay.cob_id] = (i, st)
            out.append(lay)
        return out

    def state(self, node: int) -> State | None:
        return decode_state(self.statusword[self._index[node]])

    def _enable(self) -> None:
        """Walk every node to OPERATION ENABLED by RPDO controlword, one command per cycle."""
        zero = [0.0] * len(self.nodes)
        for _ in range(self.config.enable_cycles):
            done = True
            for node in self.nodes:
                i = self._index[node]
                self.statusword[i] = self.sdo_read(node, 0x6041, 0)
                st = decode_state(self.statusword[i])
                if st is State.OPERATION_ENABLED:
                    continue
                done = False
                cmd = path_to(st, State.OPERATION_ENABLED) if st is not None else None
                if cmd is Command.FAULT_RESET:
                    # the drive acts on the rising edge of bit 7: low first, then high
                    self._cw[i] = 0x0000 if self._cw[i] & 0x80 else 0x0080
                elif cmd is not None:
                    self._cw[i] = command_word(cmd)
            if done:
                return
            self.send_torques(zero)
            self.sync()
        bad = [n for n in self.nodes if self.state(n) is not State.OPERATION_ENABLED]
        raise MasterError(f"node(s) {bad} not OPERATION ENABLED after "
                          f"{self.config.enable_cycles} cycles (states: "
                          f"{[str(self.state(n)) for n in bad]})")

    # ------------------------------------------------------------------ the cycle
    def sync(self) -> tuple[list[float], list[float]]:
        """SYNC out, then the TPDO1s: (q, qd) of every node in SI (lists updated in place).

        A node whose TPDO1 does not come in time keeps its previous values (``fresh`` False
        for it, ``missed`` counts it).
        """
        fresh = self.fresh
        for i in range(len(fresh)):
            fresh[i] = False
        self.bus.send(self._sync)
        handle = self._handle
        recv = self.bus.recv
        if self._pump is not None:
            self._pump()
            while (msg := recv(0.0)) is not None:
                handle(msg)
        else:
            end = time.monotonic() + self.config.timeout
            while not all(fresh) and (left := end - time.monotonic()) > 0:
                msg = recv(left)
                if msg is not None:
                    handle(msg)
        self.missed += len(fresh) - sum(fresh)
        return self.q, self.qd

    @property
    def torque_quantum(self) -> tuple[float, ...]:
        """N m per unit of the RPDO's target torque, per node (from 0x6076 read at start-up)."""
        return tuple(1.0 / x if x > 0.0 else 0.0 for x in self._nm_per)

    def send_torques(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        """RPDO1 to every node: its controlword + torque (N m -> per mille of 0x6076).

        Takes effect at the drives' next SYNC. A non-finite torque is sent as 0.
        """
        st = self._rpdo_st
        cw = self._cw
        nm_per = self._nm_per
        send = self.bus.send
        for i, msg in enumerate(self._rpdo):
            x = tau[i] * nm_per[i]
            p = 0 if x != x else 32767 if x >= 32767 else -32768 if x <= -32768 else round(x)
            st.pack_into(msg.data, 0, cw[i], p)
            send(msg)

    def shutdown(self) -> None:
        """Zero torque, disable voltage, one cycle, then NMT pre-operational."""
        for i in range(len(self._cw)):
            self._cw[i] = command_word(Command.DISABLE_VOLTAGE)
        self.send_torques([0.0] * len(self._cw))
        self.sync()
        self._send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, 0)))
        self._drain()
