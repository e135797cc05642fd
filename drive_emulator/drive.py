"""One emulated CiA-402 servodrive: a CANopen slave with the power state machine behind it.

Owns, per node: NMT (boot-up, pre-operational / operational / stopped, reset node, reset
communication), the SDO server over its object store, PDOs (mapping changeable by SDO in
pre-operational, compiled to one ``struct`` each), heartbeat producer and consumer, EMCY with
error register and 0x603F, the power state machine and what each state does to the torque
(CST, CSP through the cascade, quick stop ramps, fault reaction), and the drive monitoring
(over-speed, following error, SYNC loss, RPDO deadline, heartbeat loss, injected faults), and
the holding brake (0x60FE:01 bit 0, 0x2050): engaged whenever the power stage is off (not
OPERATION ENABLED, nor ramping down in QUICK STOP ACTIVE / FAULT REACTION ACTIVE: it engages at
the end of the ramp, as real drives do) and for 0x2050:02 ms after entering OPERATION ENABLED
(default 0); engaged, it holds the joint where it engaged against
a load up to its holding torque 0x2050:01 (a stiff PID lock on the drive's own sensors, taking
at engagement the torque the motor held, so that nothing sags) and slips beyond, a friction of
that torque. Its torque is added to the motor's (0x6077 reports the motor's alone).
Must not own the physics or the sensors (the emulator's :class:`Host` holds them and hands each
SYNC's readings in) nor read a clock: time is the SYNC count, or ``now`` passed to ``tick``
(the drive's own clock: heartbeats, SYNC watchdog and RPDO deadline run on it, so they
fire when the master, and with it the SYNCs, is gone).

SYNC semantics (docs/design.md): the targets received since the previous SYNC take effect at the
SYNC, the sensors are latched at the SYNC, the TPDOs go out right after, and the torque that
:meth:`DriveNode.on_sync` returns is held over the period that follows. The SYNC's counter
(CiA 301, 1..0x1019; 0 for a SYNC without one) is latched with the sensors into 0x2051, which
TPDO1 maps, so that the master can tell which SYNC a sample answers; 0x2052 is the velocity
0x606C in the 24 bits TPDO1 has left for it.
"""

from __future__ import annotations

import logging
import math
import operator
import struct
from collections.abc import Callable
from typing import Protocol

import can

from drive_emulator.cascade import VELOCITY_BANDWIDTH, CascadeGains, PidCascade
from drive_emulator.cia402 import POWERED, PowerStateMachine
from drive_emulator.objects import ObjectStore, SdoAbort
from drive_emulator.sdo import SdoServer
from protocol.cia301 import (
    COB_EXTENDED,
    COB_INVALID,
    EMCY_REGISTER,
    HEARTBEAT,
    SDO_TX,
    Abort,
    Emcy,
    ErrorRegister,
    NmtCommand,
    NmtState,
    valid_transmission_type,
)
from protocol.cia402 import SW, Mode, QuickStop, State
from protocol.datatypes import Value
from protocol.eds import Dictionary, load_dictionary
from protocol.pdo import (
    MAX_PDO_BITS,
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    Codec,
    MappedObject,
    compile_codec,
)
from protocol.scaling import Scaling

__all__ = ["DriveNode", "Host", "INJECTABLE_FAULTS"]

log = logging.getLogger(__name__)

INJECTABLE_FAULTS = (Emcy.OVER_TEMPERATURE, Emcy.FOLLOWING_ERROR, Emcy.OVER_SPEED)
#: 0x1006 values accepted (us) besides 0: what real drives' SYNC units typically take.
#: rad/s: the holding brake's lock (well under the 1 kHz SYNC rate, far above the cascade's)
BRAKE_BANDWIDTH = 250.0
#: 0x2052: the 24-bit velocity saturates here (units of 0x606C)
VEL24_MAX = (1 << 23) - 1
#: rad/s: the zero of the stop ramp's PI velocity loop (below the cascade's 100 rad/s bandwidth)
RAMP_ZERO = 50.0
CYCLE_RANGE_US = (250, 100_000)
_EMCY = struct.Struct("<HBIB")  # code, error register, SYNC counter, reserved
_SUPPORTED_MODES = (Mode.NO_MODE, Mode.CSP, Mode.CST)
_ST_OE = State.OPERATION_ENABLED
_ST_QSA = State.QUICK_STOP_ACTIVE
_ST_FRA = State.FAULT_REACTION_ACTIVE
_ST_FAULT = State.FAULT


class Host(Protocol):
    """What a drive needs from the emulator hosting it."""

    period: float  # s, physics period per SYNC

    @property
    def k(self) -> int:
        """SYNCs processed so far (the index of the next SYNC)."""
        ...

    def send(self, msg: can.Message) -> None: ...

    def cob_ids_changed(self) -> None: ...

    def set_sensor_fault(self, axis: int, sensor: str, gain: float, offset: float,
                         drift: float) -> None: ...

    def set_period(self, period: float) -> None:
        """The master's cycle period (s, from 0x1006): the physics advances by it per SYNC."""
        ...

    def restart_physics(self) -> None: ...


def _wrap32(x: int) -> int:
    """Two's-complement wrap to INTEGER32 (a multi-turn counter overflowing)."""
    return ((x + 0x80000000) & 0xFFFFFFFF) - 0x80000000


def _restricted_cob(cob: int) -> bool:
    """CiA 301 restricted COB-IDs (NMT, SYNC/EMCY/TIME range, SDO, NMT error control, LSS)."""
    return (cob <= 0x7F or 0x101 <= cob <= 0x180 or 0x581 <= cob <= 0x5FF
            or 0x601 <= cob <= 0x67F or 0x6E0 <= cob <= 0x6FF or cob >= 0x701)


class _Pdo:
    """Runtime state of one PDO of one node (rebuilt whenever its parameters change)."""

    __slots__ = ("receive", "number", "cob_id", "valid", "tt", "codec", "slots", "getter",
                 "dlc", "msg", "last", "pending", "count", "last_k", "sent", "inhibit_syncs",
                 "event_syncs", "deadline_s", "rx_seen", "rx_t", "armed")

    def __init__(self, receive: bool, number: int) -> None:
        self.receive = receive
        self.number = number
        self.cob_id = 0
        self.valid = False
        self.tt = 0
        self.codec: Codec = struct.Struct("<")
        self.slots: tuple[int, ...] = ()
        self.getter: Callable[[list[Value]], tuple[Value, ...]] = lambda v: ()
        self.dlc = 0
        self.msg = can.Message(is_extended_id=False)
        self.last = bytearray()
        self.pending: bytes | bytearray | None = None
        self.count = 0
        self.last_k = 0
        self.sent = False
        self.inhibit_syncs = 0
        self.event_syncs = 0
        self.deadline_s = 0.0  # RPDO deadline (0x1400+n:05), s of the drive's own time
        self.rx_seen = False  # received since the last tick
        self.rx_t: float | None = None  # tick time of the last reception
        self.armed = False


class DriveNode:
    """Node ``node_id`` (= axis number), hosted by ``host``."""

    def __init__(self, node_id: int, host: Host, scaling: Scaling | None = None,
                 gains: CascadeGains | None = None,
                 factory: dict[tuple[int, int], Value] | None = None,
                 dictionary: Dictionary | None = None) -> None:
        self.id = node_id
        self.axis = node_id
        self.host = host
        self.dictionary = dictionary if dictionary is not None else load_dictionary(node_id)
        store = self.store = ObjectStore(self.dictionary)
        self.v = store.v
        period_us = round(host.period * 1e6)
        store.set_factory(0x1006, 0, period_us)
        for (index, sub), value in (factory or {}).items():
            store.set_factory(index, sub, value)
        if gains is not None:
            store.set_factory(0x2010, 1, gains.kp)
            store.set_factory(0x2010, 2, gains.kv)
            store.set_factory(0x2010, 3, gains.ki)
            store.set_factory(0x2010, 4, gains.kff)
        self.scaling = scaling if scaling is not None else self._scaling_from_store()
        s = store.slot
        self.S_ERRREG = s(0x1001)
        self.S_CYCLE = s(0x1006)
        self.S_EMCY = s(0x1014)
        self.S_HBC = s(0x1016, 1)
        self.S_HB = s(0x1017)
        self.S_SYNC_OVF = s(0x1019)
        self.S_ERRCODE = s(0x603F)
        self.S_CW = s(0x6040)
        self.S_SW = s(0x6041)
        self.S_QSO = s(0x605A)
        self.S_MODE = s(0x6060)
        self.S_MODED = s(0x6061)
        self.S_POS = s(0x6064)
        self.S_FEW = s(0x6065)
        self.S_VEL = s(0x606C)
        self.S_TT = s(0x6071)
        self.S_MAXT = s(0x6072)
        self.S_TQA = s(0x6077)
        self.S_TP = s(0x607A)
        self.S_INJ = s(0x2000, 2)
        self.S_KP, self.S_KV, self.S_KI, self.S_KFF = (s(0x2010, i) for i in (1, 2, 3, 4))
        self.S_VMAX, self.S_QST, self.S_SDT, self.S_STILL, self.S_FRT = (
            s(0x2020, i) for i in (1, 2, 3, 4, 5))
        self.S_SYNC = s(0x2030)
        self.S_SWD = s(0x2031)
        self.S_TRUE_Q = s(0x2041)
        self.S_SAMPLE_SYNC = s(0x2051)
        self.S_VEL24 = s(0x2052)
        self.S_OUTPUTS = s(0x60FE, 1)
        self.S_BRAKE_T, self.S_BRAKE_DELAY = s(0x2050, 1), s(0x2050, 2)
        self.sdo = SdoServer(store)
        self.sm = PowerStateMachine()
        self.cascade = PidCascade(CascadeGains(0.0, 0.0, 0.0, 0.0), host.period)
        self.nmt = NmtState.BOOTUP
        self.rpdos = [_Pdo(True, n) for n in (1, 2)]
        self.tpdos = [_Pdo(False, n) for n in (1, 2, 3)]  # TPDO3: the simulation's truth
        self.fault_code = 0
        self.transitions: list[int] = []  # every transition taken (diagnostics, tests)
        self.emcy_sent = 0
        self._fra_k = 0
        self._ramp_k = 0
        self._stopped = False
        self._limited = False
        self._following = False
        self._last_qd = 0.0
        self._next_hb: float | None = None
        self._sync_seen = False
        self._last_sync_t: float | None = None
        self._hb_seen = False
        self._last_hb_t: float | None = None
        # The brake's lock, tuned on the link inertia the factory velocity gain implies
        # (kv = VELOCITY_BANDWIDTH J, drive_emulator.cascade): fixed, not the user's 0x2010.
        j = (gains.kv if gains is not None and gains.kv > 0.0 else 1.0) / VELOCITY_BANDWIDTH
        w = BRAKE_BANDWIDTH
        self._brake_k = j * w * w  # N m/rad
        self._brake_d = 1.6 * j * w  # N m s/rad
        self._brake_ki = 0.2 * j * w * w * w  # N m/(rad s)
        self._braked = False  # the brake engaged at the last SYNC
        self._release_k = 0  # SYNC from which the brake is released (in OPERATION ENABLED)
        self._lock_q = 0.0
        self._lock_i = 0.0
        self._motor_tau = 0.0  # the motor's torque over the last period
        self._sync_k = 0  # host.k at the last SYNC
        self._ramp_i = 0.0  # the stop ramp's integrator (N m)
        self._install_hooks()

    # ------------------------------------------------------------------ set-up
    def _scaling_from_store(self) -> Scaling:
        g = self.store.get

        def i(index: int, sub: int) -> int:
            x = g(index, sub)
            assert isinstance(x, int)
            return x
        return Scaling.from_objects(i(0x6076, 0), (i(0x608F, 1), i(0x608F, 2)),
                                    (i(0x6090, 1), i(0x6090, 2)), (i(0x6091, 1), i(0x6091, 2)))

    def _install_hooks(self) -> None:
        h = self.store.hooks
        h[0x1006] = self._hook_cycle
        h[0x1014] = self._hook_emcy_cob
        h[0x1016] = self._hook_consumer
        h[0x1017] = self._hook_heartbeat
        h[0x1019] = self._hook_sync_overflow
        for pdo in (*self.rpdos, *self.tpdos):
            h[self._comm_base(pdo)] = self._make_comm_hook(pdo)
            h[self._map_base(pdo)] = self._make_map_hook(pdo)
        h[0x6040] = self._hook_controlword
        h[0x6060] = self._hook_mode
        h[0x605A] = self._hook_quick_stop
        h[0x2000] = self._hook_inject
        h[0x2001] = self._make_sensor_hook("position", 0x2001)
        h[0x2002] = self._make_sensor_hook("velocity", 0x2002)
        h[0x2010] = self._hook_gains
        h[0x2040] = self._hook_restart

    def _hook_consumer(self, sub: int, value: Value) -> None:
        self.v[self.S_HBC] = value
        self._last_hb_t = None
        self.host.cob_ids_changed()  # the producer's heartbeat id is now listened to

    def _comm_base(self, pdo: _Pdo) -> int:
        return (RPDO_COMM if pdo.receive else TPDO_COMM) + pdo.number - 1

    def _map_base(self, pdo: _Pdo) -> int:
        return (RPDO_MAP if pdo.receive else TPDO_MAP) + pdo.number - 1

    def _rebuild_pdo(self, pdo: _Pdo) -> None:
        """Recompute a PDO's runtime state from its objects (only at configuration time)."""
        g = self.store.get
        comm, mapping = self._comm_base(pdo), self._map_base(pdo)
        cob = int(g(comm, 1))
        pdo.cob_id = cob & 0x7FF
        pdo.tt = int(g(comm, 2))
        count = int(g(mapping, 0))
        objects = tuple(MappedObject.from_value(int(g(mapping, i))) for i in range(1, count + 1))
        try:
            pdo.codec = compile_codec(objects, self.dictionary)
        except ValueError:
            pdo.codec = struct.Struct("<")
            objects = ()
        pdo.valid = not cob & COB_INVALID
        pdo.slots = tuple(self.store.slot(o.index, o.subindex) for o in objects)
        if len(pdo.slots) == 1:
            one = operator.itemgetter(pdo.slots[0])
            pdo.getter = lambda v: (one(v),)
        elif pdo.slots:
            pdo.getter = operator.itemgetter(*pdo.slots)
        else:
            pdo.getter = lambda v: ()
        pdo.dlc = pdo.codec.size
        pdo.msg = can.Message(arbitration_id=pdo.cob_id, data=bytearray(pdo.dlc),
                              is_extended_id=False)
        pdo.last = bytearray(pdo.dlc)
        pdo.pending = None
        pdo.count = 0
        pdo.sent = False
        period = self.host.period
        if not pdo.receive:
            pdo.inhibit_syncs = math.ceil(int(g(comm, 3)) * 1e-4 / period - 1e-9)
            pdo.event_syncs = math.ceil(int(g(comm, 5)) * 1e-3 / period - 1e-9)
        else:
            pdo.deadline_s = int(g(comm, 5)) * 1e-3
            pdo.armed = False
            pdo.rx_t = None

    def _rebuild_all(self) -> None:
        for p in (*self.rpdos, *self.tpdos):
            self._rebuild_pdo(p)
        self.host.cob_ids_changed()

    def _make_comm_hook(self, pdo: _Pdo) -> Callable[[int, Value], None]:
        comm = self._comm_base(pdo)

        def hook(sub: int, value: Value) -> None:
            assert isinstance(value, int)
            if sub == 1:
                old = int(self.store.get(comm, 1))
                if value & COB_EXTENDED:
                    raise SdoAbort(Abort.VALUE_INVALID, "29-bit ids are not supported")
                new_valid = not value & COB_INVALID
                if new_valid and not old & COB_INVALID and (value & 0x7FF) != (old & 0x7FF):
                    raise SdoAbort(Abort.VALUE_INVALID, "COB-ID changed while the PDO is valid")
                if new_valid and _restricted_cob(value & 0x7FF):
                    raise SdoAbort(Abort.VALUE_INVALID, "restricted COB-ID")
                if new_valid:
                    self._check_mapping(pdo, int(self.store.get(self._map_base(pdo), 0)))
            elif sub == 2 and not valid_transmission_type(value):
                raise SdoAbort(Abort.VALUE_INVALID, "transmission type not supported")
            self.store.v[self.store.slot(comm, sub)] = value
            self._rebuild_pdo(pdo)
            if sub == 1:
                self.host.cob_ids_changed()
        return hook

    def _check_entry(self, pdo: _Pdo, value: int) -> None:
        if value == 0:
            return
        obj = MappedObject.from_value(value)
        try:
            entry = self.dictionary.entry(obj.index, obj.subindex)
        except KeyError:
            raise SdoAbort(Abort.NO_OBJECT) from None
        if not entry.pdo_mappable or (entry.writable if pdo.receive else entry.readable) is False:
            raise SdoAbort(Abort.NOT_MAPPABLE)
        if obj.bits != entry.dtype.bits:
            raise SdoAbort(Abort.INCOMPATIBLE, "partial or oversized mapping")

    def _check_mapping(self, pdo: _Pdo, count: int) -> None:
        mapping = self._map_base(pdo)
        bits = 0
        for i in range(1, count + 1):
            value = int(self.store.get(mapping, i))
            if value == 0:
                raise SdoAbort(Abort.INCOMPATIBLE, f"mapping entry {i} is empty")
            self._check_entry(pdo, value)
            bits += value & 0xFF
        if bits > MAX_PDO_BITS:
            raise SdoAbort(Abort.PDO_LENGTH)

    def _make_map_hook(self, pdo: _Pdo) -> Callable[[int, Value], None]:
        comm, mapping = self._comm_base(pdo), self._map_base(pdo)

        def hook(sub: int, value: Value) -> None:
            assert isinstance(value, int)
            if self.nmt != NmtState.PRE_OPERATIONAL:
                raise SdoAbort(Abort.STORE_STATE, "PDO mapping changes only in pre-operational")
            if not int(self.store.get(comm, 1)) & COB_INVALID:
                raise SdoAbort(Abort.STORE_STATE, "PDO is valid: set bit 31 of its COB-ID first")
            if sub == 0:
                if value > 8:
                    raise SdoAbort(Abort.VALUE_HIGH)
                self._check_mapping(pdo, value)
            else:
                if int(self.store.get(mapping, 0)) != 0:
                    raise SdoAbort(Abort.STORE_STATE, "set the number of entries to 0 first")
                self._check_entry(pdo, value)
            self.store.v[self.store.slot(mapping, sub)] = value
            self._rebuild_pdo(pdo)
        return hook

    def _hook_cycle(self, sub: int, value: Value) -> None:
        assert isinstance(value, int)
        if value == 0:
            return  # SYNC watchdog off; the physics keeps its period
        lo, hi = CYCLE_RANGE_US
        if value < lo:
            raise SdoAbort(Abort.VALUE_LOW, f"cycle period must be 0 or {lo}..{hi} us")
        if value > hi:
            raise SdoAbort(Abort.VALUE_HIGH, f"cycle period must be 0 or {lo}..{hi} us")
        if self.sm.powered and value != round(self.host.period * 1e6):
            raise SdoAbort(Abort.STORE_STATE, "cycle period changes only with the power off")
        self.host.set_period(value * 1e-6)

    def _hook_sync_overflow(self, sub: int, value: Value) -> None:
        # CiA 301: 1 is reserved; the counter's length changes only while no cycle is set
        if value == 1:
            raise SdoAbort(Abort.VALUE_INVALID, "synchronous counter overflow value 0 or 2..240")
        if int(self.v[self.S_CYCLE]) != 0:
            raise SdoAbort(Abort.STORE_STATE, "0x1019 changes only while 0x1006 is 0")

    def period_changed(self) -> None:
        """The host's period changed: the cascade's dt and the PDO timers in SYNCs follow."""
        self.cascade.dt = self.host.period
        for p in (*self.rpdos, *self.tpdos):
            self._rebuild_pdo(p)

    def _hook_restart(self, sub: int, value: Value) -> None:
        if value == 1:
            self.host.restart_physics()

    def _hook_emcy_cob(self, sub: int, value: Value) -> None:
        assert isinstance(value, int)
        old = int(self.v[self.S_EMCY])
        if value & COB_EXTENDED:
            raise SdoAbort(Abort.VALUE_INVALID, "29-bit ids are not supported")
        valid = not value & COB_INVALID
        if valid and not old & COB_INVALID and (value & 0x7FF) != (old & 0x7FF):
            raise SdoAbort(Abort.VALUE_INVALID, "COB-ID changed while EMCY is valid")
        if valid and _restricted_cob(value & 0x7FF) and (value & 0x7FF) != 0x80 + self.id:
            raise SdoAbort(Abort.VALUE_INVALID, "restricted COB-ID")

    def _hook_heartbeat(self, sub: int, value: Value) -> None:
        self._next_hb = None

    def _hook_controlword(self, sub: int, value: Value) -> None:
        assert isinstance(value, int)
        self.v[self.S_CW] = value
        self._controlword(value)
        self._update_statusword()

    def _hook_mode(self, sub: int, value: Value) -> None:
        if value not in _SUPPORTED_MODES:
            raise SdoAbort(Abort.VALUE_INVALID, f"mode {value!r} is not supported (0, 8, 10)")
        self.v[self.S_MODE] = value
        self._apply_mode()

    def _hook_quick_stop(self, sub: int, value: Value) -> None:
        assert isinstance(value, int)
        self.sm.quick_stop_option = QuickStop(value)

    def _hook_inject(self, sub: int, value: Value) -> None:
        if value not in INJECTABLE_FAULTS:
            raise SdoAbort(Abort.VALUE_INVALID, "injectable faults: 0x4310, 0x8611, 0x8400")
        assert isinstance(value, int)
        self.v[self.S_INJ] = value
        self.fault(value)

    def _make_sensor_hook(self, sensor: str, index: int) -> Callable[[int, Value], None]:
        def hook(sub: int, value: Value) -> None:
            vals = [float(self.store.get(index, i)) for i in (1, 2, 3)]
            vals[sub - 1] = float(value)
            self.host.set_sensor_fault(self.axis, sensor, vals[0], vals[1], vals[2])
        return hook

    def _hook_gains(self, sub: int, value: Value) -> None:
        vals = [float(self.v[s]) for s in (self.S_KP, self.S_KV, self.S_KI, self.S_KFF)]
        vals[sub - 1] = float(value)
        self.cascade.set_gains(CascadeGains(*vals))

    def _load_gains(self) -> None:
        self.cascade.set_gains(CascadeGains(
            *(float(self.v[s]) for s in (self.S_KP, self.S_KV, self.S_KI, self.S_KFF))))

    # ------------------------------------------------------------------ sending
    def _send(self, can_id: int, data: bytes) -> None:
        self.host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _emcy(self, code: int, register: int) -> None:
        cob = int(self.v[self.S_EMCY])
        if self.nmt == NmtState.STOPPED or cob & COB_INVALID:
            return
        self.emcy_sent += 1
        self._send(cob & 0x7FF, _EMCY.pack(code, register, self.host.k & 0xFFFFFFFF, 0))

    # ------------------------------------------------------------------ NMT
    def boot(self) -> None:
        """Power-on / reset node: defaults, boot-up message, PRE-OPERATIONAL."""
        self.store.reset()
        self._reset_application()
        self._boot_communication()

    def _reset_application(self) -> None:
        self.sm = PowerStateMachine()
        self.transitions.append(self.sm.boot())
        self.sm.quick_stop_option = QuickStop(int(self.v[self.S_QSO]))
        self.fault_code = 0
        self.cascade.reset()
        self._load_gains()
        for idx in (0x2001, 0x2002):
            # the runtime sensor faults are the drive's objects: back to healthy
            sensor = "position" if idx == 0x2001 else "velocity"
            self.host.set_sensor_fault(self.axis, sensor, 1.0, 0.0, 0.0)
        self._apply_mode()
        self._update_statusword()

    def _boot_communication(self) -> None:
        self.sdo.reset()
        self._rebuild_all()
        self.nmt = NmtState.BOOTUP
        self._send(HEARTBEAT + self.id, b"\x00")
        self.nmt = NmtState.PRE_OPERATIONAL
        self._next_hb = None
        self._last_sync_t = None
        self._last_hb_t = None

    def on_nmt(self, command: int) -> None:
        if command == NmtCommand.START:
            if self.nmt in (NmtState.PRE_OPERATIONAL, NmtState.STOPPED):
                self.nmt = NmtState.OPERATIONAL
                for p in (*self.rpdos, *self.tpdos):
                    p.count = 0
                    p.sent = False
                    p.pending = None
                    p.armed = False
                    p.rx_t = None
        elif command in (NmtCommand.STOP, NmtCommand.PRE_OPERATIONAL):
            if self.nmt == NmtState.OPERATIONAL and self.sm.powered:
                self.fault(Emcy.COMMUNICATION)
            self.nmt = (NmtState.STOPPED if command == NmtCommand.STOP
                        else NmtState.PRE_OPERATIONAL)
        elif command == NmtCommand.RESET_NODE:
            self.boot()
        elif command == NmtCommand.RESET_COMMUNICATION:
            if self.nmt == NmtState.OPERATIONAL and self.sm.powered:
                self.fault(Emcy.COMMUNICATION)
            self.store.reset(0x1000, 0x1FFF)
            self._boot_communication()

    # ------------------------------------------------------------------ SDO
    def on_sdo(self, data: bytes | bytearray) -> None:
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return
        response = self.sdo.handle(data)
        if response is not None:
            self._send(SDO_TX + self.id, response)

    # ------------------------------------------------------------------ PDO reception
    def on_rpdo(self, pdo: _Pdo, data: bytes | bytearray) -> None:
        if self.nmt != NmtState.OPERATIONAL or not pdo.valid:
            return
        if len(data) < pdo.dlc:
            self._emcy(Emcy.PDO_LENGTH, int(self.v[self.S_ERRREG]) | ErrorRegister.GENERIC
                       | ErrorRegister.COMMUNICATION)
            return
        # the deadline watches reception (tick), not the SYNCs: a dead master sends neither
        pdo.rx_seen = True
        pdo.armed = True
        if pdo.tt <= 240:
            pdo.pending = data  # takes effect at the next SYNC
            return
        self._apply_rpdo(pdo, data)
        self._controlword(int(self.v[self.S_CW]))
        self._apply_mode()
        self._update_statusword()

    def _apply_rpdo(self, pdo: _Pdo, data: bytes | bytearray) -> None:
        v = self.v
        for s, x in zip(pdo.slots, pdo.codec.unpack_from(data), strict=True):
            v[s] = x

    def on_heartbeat_seen(self) -> None:
        self._hb_seen = True

    # ------------------------------------------------------------------ state machine
    def _fault_cleared(self) -> bool:
        if self.fault_code == Emcy.OVER_SPEED and not self.v[self.S_INJ]:
            return abs(self._last_qd) <= float(self.v[self.S_VMAX])
        return True

    def _controlword(self, cw: int) -> None:
        sm = self.sm
        before = sm.state
        t = sm.controlword(cw, self._fault_cleared())
        if not t:
            return
        self.transitions.append(t)
        if t == 15:
            self.fault_code = 0
            self.v[self.S_INJ] = 0
            self.v[self.S_ERRCODE] = 0
            self.v[self.S_ERRREG] = 0
            self._emcy(Emcy.RESET, 0)
        if sm.state in POWERED and before not in POWERED:
            self.cascade.reset()
        if sm.state is _ST_OE and before is not _ST_OE:
            self._release_k = self.host.k + math.ceil(
                int(self.v[self.S_BRAKE_DELAY]) * 1e-3 / self.host.period - 1e-9)
        if sm.state is _ST_QSA:
            self._ramp_k = self.host.k
            self._stopped = False
            # at rest the motor's torque is the load's (a link held against gravity stays held)
            self._ramp_i = self._motor_tau if abs(self._last_qd) < float(
                self.v[self.S_STILL]) else 0.0

    def _apply_mode(self) -> None:
        mode = int(self.v[self.S_MODE])
        if mode in _SUPPORTED_MODES and mode != self.v[self.S_MODED]:
            self.v[self.S_MODED] = mode
            self.cascade.reset()

    def fault(self, code: int) -> None:
        """Transition 13 for ``code`` (an EMCY code), EMCY out; ignored while already faulted."""
        t = self.sm.fault()
        if not t:
            return
        self.transitions.append(t)
        self.fault_code = code
        register = ErrorRegister.GENERIC | EMCY_REGISTER.get(Emcy(code), 0)
        self.v[self.S_ERRCODE] = code
        self.v[self.S_ERRREG] = register
        self._emcy(code, register)
        self._fra_k = self.host.k
        self._ramp_i = 0.0  # a fault: the motor's last torque says nothing
        if not self.sm.powered_at_fault:
            self.transitions.append(self.sm.fault_reaction_done())
        self._update_statusword()

    def _update_statusword(self) -> None:
        st = self.sm.state
        sw = self.sm.statusword_bits() | SW.REMOTE
        if st is _ST_OE and self.v[self.S_MODED] in (Mode.CSP, Mode.CST):
            sw |= SW.FOLLOWS_TARGET
        if self._limited:
            sw |= SW.INTERNAL_LIMIT
        if self._following:
            sw |= SW.FOLLOWING_ERROR
        if st is _ST_QSA and self._stopped:
            sw |= SW.TARGET_REACHED
        self.v[self.S_SW] = sw

    # ------------------------------------------------------------------ SYNC
    def _brake(self, qd: float, limit: float) -> float:
        """The stop ramp: a PI velocity loop to standstill (the drive's own, as a real drive
        stops a load: the integrator takes gravity); conditional integration at the limit."""
        kv = self.cascade.kv
        integ = self._ramp_i - RAMP_ZERO * kv * qd * self.host.period
        u = integ - kv * qd
        if u > limit:
            if qd > 0.0:
                self._ramp_i = integ
            return limit
        if u < -limit:
            if qd < 0.0:
                self._ramp_i = integ
            return -limit
        self._ramp_i = integ
        return u

    def on_sync(self, pcount: int, q: float, qd: float, counter: int = 0) -> float:
        """One SYNC: targets take effect, sensors (this axis' readings) latched, TPDOs out.
        ``counter``: the SYNC's counter byte (0: none), latched into 0x2051.

        Returns the torque (N m) held until the next SYNC.
        """
        v = self.v
        sm = self.sm
        k = self.host.k
        operational = self.nmt == NmtState.OPERATIONAL
        self._sync_seen = True
        self._last_qd = qd
        if operational:
            for p in self.rpdos:
                if p.pending is not None:
                    self._apply_rpdo(p, p.pending)
                    p.pending = None
            self._controlword(int(v[self.S_CW]))
            self._apply_mode()
        st = sm.state
        if st is not _ST_FRA and st is not _ST_FAULT and abs(qd) > float(v[self.S_VMAX]):
            self.fault(Emcy.OVER_SPEED)
            st = sm.state
        # Limits are computed as permille * rated / 1e6, the expression the targets use, so a
        # target exactly at the limit is not clipped by a rounding difference.
        rated = self.scaling.rated_torque_mnm
        maxt = int(v[self.S_MAXT])
        limit = (maxt if maxt < 1000 else 1000) * rated / 1e6
        tau = 0.0
        self._limited = False
        self._following = False
        if st is _ST_OE:
            mode = v[self.S_MODED]
            if mode == Mode.CST:
                tau = int(v[self.S_TT]) * rated / 1e6
                if tau > limit:
                    tau, self._limited = limit, True
                elif tau < -limit:
                    tau, self._limited = -limit, True
            elif mode == Mode.CSP:
                target = int(v[self.S_TP])
                window = int(v[self.S_FEW])
                if window != 0xFFFFFFFF and abs(target - pcount) > window:
                    self._following = True
                    self.fault(Emcy.FOLLOWING_ERROR)
                    st = sm.state
                else:
                    tau = self.cascade.step(self.scaling.position_to_si(target), q, qd, limit)
                    self._limited = self.cascade.saturated
        if st is _ST_QSA:
            option = sm.quick_stop_option
            if option in (QuickStop.SLOW_DOWN, QuickStop.SLOW_DOWN_STAY):
                lim = int(v[self.S_SDT]) * rated / 1e6
            elif option in (QuickStop.QUICK_STOP_RAMP, QuickStop.QUICK_STOP_RAMP_STAY):
                lim = int(v[self.S_QST]) * rated / 1e6
            else:
                lim = limit  # current / voltage limit: the drive's torque limit
            tau = self._brake(qd, lim)
            if not self._stopped and (
                    abs(qd) < float(v[self.S_STILL])
                    or (k - self._ramp_k) * self.host.period * 1000.0 >= int(v[self.S_FRT])):
                self._stopped = True
                t = sm.quick_stop_done()
                if t:
                    self.transitions.append(t)
                    tau = 0.0
        elif st is _ST_FRA:
            if (abs(qd) < float(v[self.S_STILL])
                    or (k - self._fra_k) * self.host.period * 1000.0 >= int(v[self.S_FRT])):
                self.transitions.append(sm.fault_reaction_done())
            else:
                tau = self._brake(qd, int(v[self.S_QST]) * rated / 1e6)
        v[self.S_POS] = _wrap32(pcount)
        vel = v[self.S_VEL] = self.scaling.velocity_from_si(qd)
        v[self.S_VEL24] = VEL24_MAX if vel > VEL24_MAX else -VEL24_MAX if vel < -VEL24_MAX else vel
        v[self.S_SAMPLE_SYNC] = counter
        v[self.S_TQA] = self.scaling.torque_from_si(tau)
        v[self.S_SYNC] = k & 0xFFFFFFFF
        motor = tau
        if k < self._sync_k:  # the emulator restarted its physics (0x2040): a new pose
            self._braked = False
            self._release_k = 0  # enabled then: released (the simulation's time 0)
        self._sync_k = k
        st = sm.state  # after this SYNC's transitions: a ramp that ended brakes at once
        if (st is not _ST_OE and st is not _ST_QSA and st is not _ST_FRA
                or k < self._release_k):
            tau += self._hold(q, qd, tau)
            v[self.S_OUTPUTS] = int(v[self.S_OUTPUTS]) | 1
        else:
            self._braked = False
            v[self.S_OUTPUTS] = int(v[self.S_OUTPUTS]) & ~1
        self._motor_tau = motor
        self._update_statusword()
        if operational:
            self._transmit_tpdos(k)
        return tau

    def _hold(self, q: float, qd: float, motor: float) -> float:
        """The holding brake's torque this period with the motor's ``motor`` (see the module
        docstring): stuck, it makes the joint's torque (motor + brake) that of a stiff lock
        whose integrator carries the load (stiction: the motor's torque changes nothing);
        beyond its holding torque it slips."""
        limit = int(self.v[self.S_BRAKE_T]) * 1e-3
        if not self._braked:  # engages here: locked at this pose, taking the motor's load
            self._braked = True
            self._lock_q = q
            self._lock_i = self._motor_tau
        e = q - self._lock_q
        integ = self._lock_i - self._brake_ki * e * self.host.period
        b = integ - self._brake_k * e - self._brake_d * qd - motor
        if -limit <= b <= limit:
            self._lock_i = integ
            return b
        # slipping: a friction of the holding torque, locked again where it comes to rest
        self._lock_q = q
        self._lock_i = motor + (limit if b > 0.0 else -limit)
        return -limit if b < 0.0 else limit

    def _transmit_tpdos(self, k: int) -> None:
        v = self.v
        send = self.host.send
        for p in self.tpdos:
            if not p.valid:
                continue
            tt = p.tt
            if 1 <= tt <= 240:
                p.count += 1
                if p.count < tt:
                    continue
                p.count = 0
                p.codec.pack_into(p.msg.data, 0, *p.getter(v))
                send(p.msg)
                continue
            data = p.msg.data
            p.codec.pack_into(data, 0, *p.getter(v))
            changed = data != p.last
            if tt == 0:
                go = changed or not p.sent
            else:
                since = k - p.last_k
                go = (not p.sent or (changed and since >= p.inhibit_syncs)
                      or (p.event_syncs > 0 and since >= p.event_syncs))
            if go:
                p.last[:] = data
                p.last_k = k
                p.sent = True
                send(p.msg)

    # ------------------------------------------------------------------ time
    def tick(self, now: float) -> None:
        """Time-based services at time ``now`` (s, any monotonic clock): heartbeat producer,
        SYNC watchdog, RPDO deadline, heartbeat consumer. Never called in lockstep unless the
        caller wants heartbeats; a SYNC, heartbeat or RPDO seen since the last tick counts as
        seen at ``now``.
        """
        v = self.v
        if self._sync_seen:
            self._sync_seen = False
            self._last_sync_t = now
        if self._hb_seen:
            self._hb_seen = False
            self._last_hb_t = now
        for p in self.rpdos:
            if p.rx_seen:
                p.rx_seen = False
                p.rx_t = now
        if self.nmt == NmtState.BOOTUP:
            return
        hb = int(v[self.S_HB])
        if hb:
            if self._next_hb is None:
                self._next_hb = now + hb * 1e-3
            elif now >= self._next_hb:
                self._send(HEARTBEAT + self.id, bytes((int(self.nmt),)))
                self._next_hb += hb * 1e-3
                if self._next_hb <= now:
                    self._next_hb = now + hb * 1e-3
        if not self.sm.powered:
            return
        # SYNC watchdog: 0x2031 tenths of the period 0x1006 (both 0: off)
        limit = int(v[self.S_CYCLE]) * int(v[self.S_SWD]) * 1e-7
        if (limit and self.nmt == NmtState.OPERATIONAL and self._last_sync_t is not None
                and now - self._last_sync_t > limit):
            self._last_sync_t = None
            self.fault(Emcy.SYNC_LOSS)
        # RPDO deadline (0x1400+n:05) on this drive's own clock, so that it fires with no SYNC
        # either (the master gone), whatever the SYNC watchdog says
        if self.nmt == NmtState.OPERATIONAL:
            for p in self.rpdos:
                rx_t = p.rx_t
                if p.armed and p.deadline_s and rx_t is not None and now - rx_t > p.deadline_s:
                    p.armed = False
                    self.fault(Emcy.RPDO_TIMEOUT)
        hbc = int(v[self.S_HBC]) & 0xFFFF
        if hbc and self._last_hb_t is not None and now - self._last_hb_t > hbc * 1e-3:
            self._last_hb_t = None
            self.fault(Emcy.HEARTBEAT)

    @property
    def heartbeat_producer(self) -> int | None:
        """Node id whose heartbeat 0x1016:1 consumes (None: off)."""
        value = int(self.v[self.S_HBC])
        if value & 0xFFFF == 0:
            return None
        return (value >> 16) & 0x7F or None

    @property
    def state(self) -> State:
        return self.sm.state
