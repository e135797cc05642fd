"""A minimal CiA-402 master for the service: the coordinator of its CANopen services.

Owns :class:`Cia402Master` (its public API is the service's and the tests'), its
:class:`MasterConfig` and the sequence: start-up (the one-master listen, NMT boot, identity,
the configuration of each node: scaling read at start-up and never assumed (0x6076, 0x608F,
0x6090, 0x6091), the cycle period it runs at (0x1006) and the SYNC counter's overflow (0x1019),
heartbeat, quick stop option 0x605A, the holding-brake release delay 0x2050:02 where the EDS
has it, the PDOs, the mode), then per cycle: SYNC out, the TPDOs in, the RPDOs out (torques in
SI to per mille, or positions to counts); the EMCYs and TPDO2/TPDO3 decoded; the health
(latched until :meth:`Cia402Master.enable`), the bus counts and :meth:`Cia402Master.shutdown`
(a quick stop's ramp followed before it disables). It prints the bus load of the configured
cycle at start-up. The services it composes, one module each (docs/fieldbus.md "The
master's parts"): link.py (frames, tap, waits), sdo.py (the SDO client, MasterError), nmt.py
(boot, one master, boot-ups judged), pdo.py (mapping, TPDO1 judged as measurements), cia402.py
(the walk, quick stop), heartbeat.py (the consumer), sync.py (SYNC and its counter), latch.py
(the first cause). Must not import ``drive_emulator``: the master cannot tell an emulated
drive from a real one.

Drive health, watched every cycle at O(frames): heartbeats, TPDO2 statusword, EMCY, TPDO1
freshness (``max_missed`` in a row), boot-up of a node that restarted; the first cause is a
:class:`gimbal_rt.hardware.Cause` (kind, node, code, count; its text for people).

:meth:`quick_stop` and :meth:`enable` only set the controlwords the next RPDOs carry; the walks
progress in :meth:`sync` from the statuswords. One blocking part, by choice: ``enable`` redoes
the SDO configuration of a drive that booted again before its walk, after NMT
pre-operational (so that the re-mapping is allowed whatever state it was left in), a few ms;
it is called when nothing is controlled, the drives quick-stopped or faulted.

A bus that is harder to fool (docs/fieldbus.md "Frames that cannot be the drives'"), a few
comparisons per frame, judged by nmt.py (boot-ups, heartbeats) and pdo.py (TPDO1s);
a SYNC this master did not send is counted (sync.py). :meth:`Cia402Master.bus_counts` gives
the counters, :meth:`Cia402Master.bus_report` what changed since it was last asked.

Lockstep: give ``pump`` (e.g. an embedded emulator's ``poll``) and every wait becomes "let the
other side run, then look" (link.py). Without ``pump`` the master waits on the bus in real
time, up to its timeouts.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np
from numpy.typing import NDArray

from gimbal_rt.fieldbus import nmt
from gimbal_rt.fieldbus.cia402 import DISABLED, ENABLED, ENABLING, OFF, STOPPING, DriveWalk, label
from gimbal_rt.fieldbus.heartbeat import HeartbeatConsumer
from gimbal_rt.fieldbus.latch import CauseLatch
from gimbal_rt.fieldbus.link import FrameTap, Link, bus_echoes
from gimbal_rt.fieldbus.nmt import BOOT_WINDOW, OTHER_MASTER_LISTEN_S, BootWatch
from gimbal_rt.fieldbus.pdo import (
    PLAUSIBLE_ACCEL_FACTOR,
    PLAUSIBLE_COUNTS,
    RX_SLACK,
    Decoders,
    Tpdo1Tracker,
    accel_bound,
    accel_bound_cached,
    map_pdos,
)
from gimbal_rt.fieldbus.sdo import MasterError, SdoClient
from gimbal_rt.fieldbus.sync import SyncProducer
from gimbal_rt.hardware import Cause, CauseKind
from protocol.bus import BusConfig, open_bus
from protocol.busload import BusLoad, bus_load, format_load, pdo_frame_rates
from protocol.cia301 import EMCY, HEARTBEAT, NMT, SDO_RX, SDO_TX, SYNC, NmtCommand, emcy_text
from protocol.cia402 import Mode, QuickStop, State, decode_state
from protocol.eds import Dictionary, load_dictionary
from protocol.pdo import PdoLayout
from protocol.scaling import INT32_MAX, Scaling

__all__ = ["MasterConfig", "MasterError", "Cia402Master", "DriveFault", "FrameTap",
           "accel_bound", "BUS_COUNTERS", "BOOT_WINDOW", "OTHER_MASTER_LISTEN_S",
           "PLAUSIBLE_ACCEL_FACTOR", "PLAUSIBLE_COUNTS", "RX_SLACK"]

log = logging.getLogger(__name__)
#: s of TPDO1s missing in a row tolerated while the drives are walked to OPERATION ENABLED
ENABLE_GRACE_S = 0.05
_EMCY = struct.Struct("<HB5s")

#: ms a drive's holding brake (EDS 0x2050:02) stays engaged after OPERATION ENABLED: every
#: drive enabled and the cycle's first torques (the pose's hold) applied before it lets go
BRAKE_RELEASE_MS = 50
#: s a shut-down waits for the quick stop's ramp before disabling anyway
SHUTDOWN_RAMP_S = 0.5
#: What :meth:`Cia402Master.bus_counts` counts per node (key: what is counted), besides
#: ``foreign_sync`` (SYNCs this master did not send, for the whole bus).
BUS_COUNTERS = ("implausible", "duplicate", "spoofed_boot", "heartbeat", "unsent_counter",
                "stale")


@dataclass(frozen=True)
class MasterConfig:
    bus: BusConfig = BusConfig()
    nodes: tuple[int, ...] = (1, 2, 3)
    cycle: float = 1e-3  # s between SYNCs (written to the drives' 0x1006)
    mode: int = Mode.CST  # CST (10): torques; CSP (8): position targets, the drives' cascade
    heartbeat_ms: int = 100  # drives' heartbeat producer time
    heartbeat_factor: float = 3.0  # heartbeat lost after this many producer times
    max_missed: int = 3  # TPDO1s missing in a row that stop the drives
    rpdo_deadline_ms: int = 0  # drives fault when RPDOs stop for this long (0: off)
    sync_watchdog: bool = True  # False: 0x2031 = 0 (a lockstep master cannot keep the rate)
    truth_pdo: bool = False  # emulated drives: TPDO3 with the simulated true position (0x2041)
    timeout: float = 0.5  # s, real-time waits of the start-up (SDO answer, boot-up)
    tpdo_timeout: float | None = None  # s a cycle waits for its TPDO1s (None: half a cycle)
    dup_window: float = 0.05  # s listened after boot-ups / first SDO answers for duplicates
    enable_timeout: float = 1.0  # s (of cycles) allowed for the walk to OPERATION ENABLED
    #: s of the first walk in which TPDO1s missing in a row are tolerated (zero torque, brakes)
    enable_grace: float = ENABLE_GRACE_S
    #: periods without a SYNC before the drives fault (0x2031 = 10x); None: the drive's own
    sync_watchdog_periods: float | None = None
    #: rad/s^2 bounding a TPDO1's jump (docs/fieldbus.md); None: accel_bound of the model's
    #: default parameters and the drives' torque limit (0x6076 x 0x6072); 0: no check
    accel_max: float | None = None
    #: CiA 301 synchronous counter overflow value (0x1019, 2..240): SYNCs carry 1..this
    sync_overflow: int = 240

    def __post_init__(self) -> None:
        if not self.nodes or not all(isinstance(n, int) and 1 <= n <= 127 for n in self.nodes):
            raise ValueError(f"fieldbus.nodes: node ids 1..127, got {self.nodes!r}")
        if len(set(self.nodes)) != len(self.nodes):
            raise ValueError(f"fieldbus.nodes: node ids must be distinct, got {self.nodes!r}")
        if not 1e-4 <= self.cycle <= 0.1:
            raise ValueError(f"fieldbus.cycle: expected 0.0001..0.1 s, got {self.cycle!r}")
        if self.mode not in (Mode.CST, Mode.CSP):
            raise ValueError(f"fieldbus.mode: expected 10 (CST) or 8 (CSP), got {self.mode!r}")
        if not 0 <= self.heartbeat_ms <= 65535 or not 0 <= self.rpdo_deadline_ms <= 65535:
            raise ValueError("fieldbus.heartbeat_ms / rpdo_deadline_ms: expected 0..65535 ms")
        if not self.heartbeat_factor >= 1.0:
            raise ValueError(f"fieldbus.heartbeat_factor: expected >= 1, got "
                             f"{self.heartbeat_factor!r}")
        if not (isinstance(self.max_missed, int) and self.max_missed >= 1):
            raise ValueError(f"fieldbus.max_missed: expected an integer >= 1, got "
                             f"{self.max_missed!r}")
        for name in ("timeout", "enable_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"fieldbus.{name}: expected > 0 s, got {getattr(self, name)!r}")
        if self.tpdo_timeout is not None and not self.tpdo_timeout > 0:
            raise ValueError(f"fieldbus.tpdo_timeout: expected > 0 s, got {self.tpdo_timeout!r}")
        if not self.dup_window >= 0:
            raise ValueError(f"fieldbus.dup_window: expected >= 0 s, got {self.dup_window!r}")
        if not self.enable_grace >= 0:
            raise ValueError(f"fieldbus.enable_grace: expected >= 0 s, got {self.enable_grace!r}")
        if self.sync_watchdog_periods is not None and not 0.1 <= self.sync_watchdog_periods <= 100:
            raise ValueError(f"fieldbus.sync_watchdog_periods: expected 0.1..100 periods "
                             f"(0x2031: 1..1000 tenths), got {self.sync_watchdog_periods!r}")
        if (isinstance(self.sync_overflow, bool) or not isinstance(self.sync_overflow, int)
                or not 2 <= self.sync_overflow <= 240):
            raise ValueError(f"fieldbus.sync_overflow: expected an integer 2..240 (CiA 301 "
                             f"0x1019), got {self.sync_overflow!r}")
        if self.accel_max is not None and not (0 <= self.accel_max < math.inf):
            raise ValueError(f"fieldbus.accel_max: expected a finite number >= 0 rad/s^2 or "
                             f"None, got {self.accel_max!r}")


@dataclass(frozen=True)
class DriveFault:
    node: int
    code: int  # EMCY code (0: error reset)
    register: int
    data: bytes


class Cia402Master:
    """The master of ``config.nodes`` (node id = axis) on ``bus`` (opened from config if None).

    ``clock``: the time base of the heartbeat consumer (default: the SYNC count x cycle with a
    ``pump``, CLOCK_MONOTONIC without).
    """

    def __init__(self, config: MasterConfig | None = None, bus: can.BusABC | None = None,
                 pump: Callable[[], object] | None = None,
                 report: Callable[[str], None] | None = print,
                 clock: Callable[[], float] | None = None) -> None:
        self.config = cfg = config if config is not None else MasterConfig()
        self.bus = bus if bus is not None else open_bus(cfg.bus)
        self._own_bus = bus is None
        self._report = report
        self._clock = clock
        self.nodes = cfg.nodes
        n = len(cfg.nodes)
        self._index = {node: i for i, node in enumerate(cfg.nodes)}
        self.dictionaries: dict[int, Dictionary] = {x: load_dictionary(x) for x in cfg.nodes}
        self.scaling: dict[int, Scaling] = {}
        self.csp = cfg.mode == Mode.CSP
        self.torque_actual = [0] * n  # per mille of 0x6076 (TPDO2)
        self.tau_actual = [0.0] * n  # N m (TPDO2: on change, at most every inhibit time)
        self.faults: deque[DriveFault] = deque(maxlen=256)
        self.q_true = [math.nan] * n  # simulated true position (TPDO3, truth_pdo only)
        self._true_fresh = [not cfg.truth_pdo] * n
        self.load: BusLoad | None = None
        self._rpdo_st = struct.Struct("<Hi" if self.csp else "<Hh")
        self._rpdo = [can.Message(arbitration_id=(0x300 if self.csp else 0x200) + x,
                                  data=bytearray(self._rpdo_st.size), is_extended_id=False)
                      for x in cfg.nodes]
        # The services, each owning its state (module docstrings); the cause they share.
        self._latch = latch = CauseLatch()
        self._link = link = Link(
            self.bus, frozenset([NMT, SYNC, *(SDO_RX + x for x in cfg.nodes),
                                 *(m.arbitration_id for m in self._rpdo)]),
            latch, pump, cfg.timeout)
        link.handle = self._handle
        self._sdo = SdoClient(self.dictionaries, link.send, link.wait)
        self._syncp = SyncProducer(cfg.sync_overflow, bus_echoes(self.bus))
        self._boots = boots = BootWatch(n)
        self._hb = HeartbeatConsumer(cfg.nodes, cfg.heartbeat_ms, cfg.heartbeat_factor, latch)
        self._tpdo = tpdo = Tpdo1Tracker(cfg.nodes, cfg.cycle, cfg.max_missed, self._syncp,
                                         boots, latch)
        self._walk = walk = DriveWalk(cfg.nodes, latch, cfg.cycle, cfg.enable_timeout,
                                      cfg.enable_grace, tpdo.fresh)
        self._on_tpdo1 = tpdo.on_tpdo1  # bound once: the per-frame path
        # The services' lists, the same objects under the master's public names.
        self.statusword = walk.statusword
        self._state = walk.state
        self.q = tpdo.q
        self.qd = tpdo.qd
        self.fresh = tpdo.fresh  # TPDO1 of this cycle received
        self.booted = boots.booted
        # Frames that cannot be the drives' (nmt.py, pdo.py), counted per node.
        self.implausible = tpdo.implausible
        self.duplicate = tpdo.duplicate
        self.spoofed_boot = boots.spoofed_boot
        self.hb_contradiction = boots.hb_contradiction
        self.stale = tpdo.stale
        self.unsent_counter = tpdo.unsent_counter
        self._tpdo1: Decoders = {}
        self._tpdo2: Decoders = {}
        self._tpdo3: Decoders = {}
        self._nm_per = [0.0] * n
        self._target = [0] * n  # per mille (CST) or counts (CSP) the next RPDOs carry
        self._reported = {what: [0] * n for what in BUS_COUNTERS}
        self._reported_sync = 0
        self._tpdo_wait = (cfg.tpdo_timeout if cfg.tpdo_timeout is not None
                           else 0.5 * cfg.cycle)
        self._configuring = False  # enable() re-configures a drive: its NMT changes are ours
        #: Why the last enable() failed at once (a re-configuration), None if it did not.
        self.enable_error: str | None = None

    def close(self) -> None:
        if self._own_bus:
            self.bus.shutdown()

    # ------------------------------------------------------------------ the services' figures
    @property
    def k(self) -> int:
        """SYNCs sent by the cycle."""
        return self._syncp.k

    @property
    def missed(self) -> int:
        """TPDO1s that did not arrive in their cycle."""
        return self._tpdo.missed

    @property
    def foreign_sync(self) -> int:
        """SYNCs this master did not send."""
        return self._syncp.foreign

    @property
    def tx_errors(self) -> int:
        """Frames the bus refused to send."""
        return self._link.tx_errors

    @property
    def frame_tap(self) -> FrameTap | None:
        """Called for every frame sent and received (the MCAP /can/frames channel); O(1)."""
        return self._link.frame_tap

    @frame_tap.setter
    def frame_tap(self, tap: FrameTap | None) -> None:
        self._link.frame_tap = tap

    @property
    def _pump(self) -> Callable[[], object] | None:
        return self._link.pump

    @_pump.setter
    def _pump(self, pump: Callable[[], object] | None) -> None:
        self._link.pump = pump

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        """The master's own time base (s) for the heartbeat consumer."""
        if self._clock is not None:
            return self._clock()
        if self._link.pump is not None:
            return self._syncp.k * self.config.cycle
        return time.monotonic()

    # ------------------------------------------------------------------ frames
    def _handle(self, msg: can.Message) -> None:
        """Bookkeeping of every frame the master sees (TPDOs, EMCY, heartbeats, SDO answers)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        t1 = self._tpdo1.get(cob)
        if t1 is not None:
            i, st = t1
            if len(msg.data) >= st.size:
                pos, vel, cnt = st.unpack_from(msg.data)
                self._on_tpdo1(i, pos, vel, cnt)
            return
        t2 = self._tpdo2.get(cob)
        if t2 is not None:
            i, st = t2
            if len(msg.data) >= st.size:
                sw, tq = st.unpack_from(msg.data)
                self.torque_actual[i] = tq
                self.tau_actual[i] = tq / self._nm_per[i] if self._nm_per[i] else 0.0
                if sw != self.statusword[i] or self._state[i] is None:
                    self.statusword[i] = sw
                    self._walk.on_state(i, decode_state(sw))
            return
        t3 = self._tpdo3.get(cob)
        if t3 is not None:
            i, st = t3
            if len(msg.data) >= st.size:
                self.q_true[i] = st.unpack_from(msg.data)[0]
                self._true_fresh[i] = True
            return
        if cob == SYNC:
            self._syncp.heard()
            return
        node = cob & 0x7F
        i = self._index.get(node, -1)
        if i < 0:
            return
        function = cob - node
        if function == HEARTBEAT and len(msg.data) >= 1:
            self._hb.heard(i, self.now())
            state = msg.data[0] & 0x7F
            running = self._walk.phase != OFF and not self._configuring
            if state == 0:
                self._boots.on_boot(node, i, self._syncp.k, running)
            elif running:
                self._boots.on_state(i, state, self._syncp.k, self._tpdo.rx_k[i])
        elif function == EMCY and len(msg.data) == 8:
            code, reg, data = _EMCY.unpack(msg.data)
            self.faults.append(DriveFault(node, code, reg, data))
            log.warning("fieldbus: node %d EMCY 0x%04X register 0x%02X", node, code, reg)
            if (code and self._walk.phase in (ENABLED, STOPPING)
                    and self._latch.cause is None):
                self._latch.cause = Cause(
                    CauseKind.EMCY, f"node {node}: EMCY 0x{code:04X} ({emcy_text(code)}), "
                    f"error register 0x{reg:02X}", node=node, code=code)
        elif function == SDO_TX:
            self._boots.stray_sdo[i] += 1

    def _restarted(self, i: int) -> None:
        """A boot-up, then neither TPDO1 nor an operational heartbeat: the drive restarted, its
        configuration is gone (enable() redoes it)."""
        self._boots.boot_k[i] = -1
        node = self.nodes[i]
        self._boots.rebooted.add(node)
        self._state[i] = None
        self._tpdo.restart(i)  # its measurements start afresh
        if self._latch.cause is None:
            self._latch.cause = Cause(CauseKind.BOOT_UP,
                                      f"node {node}: boot-up seen (the drive restarted)",
                                      node=node)

    # ------------------------------------------------------------------ SDO client
    def sdo_read(self, node: int, index: int, sub: int, step: str = "read") -> int:
        return self._sdo.read(node, index, sub, step)

    def sdo_write(self, node: int, index: int, sub: int, value: int, step: str = "write") -> None:
        self._sdo.write(node, index, sub, value, step)

    # ------------------------------------------------------------------ start-up
    def start(self, enable: bool = True) -> BusLoad:
        """Boot, check, configure, enable. Returns (and prints) the bus load of the cycle.

        ``enable`` False: stop before the walk, the drives operational (NMT) but disabled, the
        heartbeats watched; :meth:`enable` then walks them to OPERATION ENABLED with the
        following ``sync`` / ``send_*`` calls (the control cycle's BOOTING does so, in its
        own cycles: no gap in the SYNCs between the walk and the first controlled cycle).
        MasterError naming node, step and object on any failure; the drives are left disabled.
        """
        # before anything is sent, so a refusal sends nothing either (no NMT to the drives
        # another master runs)
        nmt.no_other_master(self._link, self.nodes, self.dictionaries, self.config.cycle)
        try:
            return self._start(enable)
        except MasterError:
            self._leave_disabled()
            raise

    def _start(self, enable: bool = True) -> BusLoad:
        cfg = self.config
        link = self._link
        nmt.boot(link, self.nodes, self._boots, cfg.timeout, cfg.dup_window)
        layouts: list[PdoLayout] = []
        for node in self.nodes:
            self._identify(node)
        nmt.check_duplicates(link, self.nodes, self._boots, cfg.dup_window, "identify",
                             "0x1000:00 Device type", "SDO answers to one request")
        for node in self.nodes:
            layouts = self._configure(node)
        self._set_accel()
        self.load = bus_load(pdo_frame_rates(layouts, len(self.nodes), cfg.cycle,
                                             heartbeat_ms=cfg.heartbeat_ms), cfg.bus.bitrate)
        if self._report is not None:
            self._report(format_load(self.load, f"fieldbus bus load, {cfg.cycle * 1e3:g} ms cycle"))
        link.send(NMT, bytes((NmtCommand.START, 0)))
        now = self.now()
        for i in range(len(self.nodes)):
            self._hb.heard(i, now)
        self._walk.disable_all()
        if not enable:
            self._walk.phase = DISABLED
            return self.load
        self._walk.begin(self._syncp.k)
        while self._walk.phase == ENABLING:
            self._send_rpdos()
            self.sync()
        if self._walk.phase != ENABLED:
            cause = self._latch.cause
            raise MasterError(str(cause) if cause is not None
                              else "enable: the walk to OPERATION ENABLED stopped")
        # What happens between start() and the first cycle is not seen here (a simulation
        # restarting its physics, a brake released): the TPDO1 check starts afresh then.
        for i in range(len(self.nodes)):
            self._tpdo.restart(i)
        return self.load

    def _set_accel(self) -> None:
        """The acceleration bound of the TPDO1 check per node (node id = axis)."""
        accel = self._tpdo.accel
        a = self.config.accel_max
        if a is not None:
            for i in range(len(accel)):
                accel[i] = a
            return
        tau = [0.0, 0.0, 0.0]
        for node, sc in self.scaling.items():
            d = self.dictionaries[node]
            try:
                per_mille = max(1000, int(d.default(0x6072, 0)))
            except (KeyError, TypeError, ValueError):
                per_mille = 1000
            if 1 <= node <= 3:
                tau[node - 1] = sc.rated_torque_mnm * 1e-3 * per_mille / 1000
        for j in range(3):  # an axis without a drive here: as strong as the strongest
            tau[j] = tau[j] or max(tau)
        bound = accel_bound_cached(tuple(tau))
        for i, node in enumerate(self.nodes):
            accel[i] = bound[node - 1] if 1 <= node <= 3 else max(bound)

    def _identify(self, node: int) -> None:
        want = self.dictionaries[node].default(0x1000, 0)
        got = self.sdo_read(node, 0x1000, 0, "identify")
        if got != want:
            raise MasterError(f"{self._sdo.what(node, 0x1000, 0, 'identify')}: the device says "
                              f"0x{got:08X}, the EDS 0x{int(want):08X}: not the drive the EDS "
                              f"describes")

    def _configure(self, node: int) -> list[PdoLayout]:
        """Scaling, cycle period, heartbeat, PDO mapping and mode of one node (pre-operational)."""
        cfg = self.config
        i = self._index[node]

        def r(index: int, sub: int) -> int:
            return self.sdo_read(node, index, sub, "scaling")
        try:
            sc = Scaling.from_objects(r(0x6076, 0), (r(0x608F, 1), r(0x608F, 2)),
                                      (r(0x6090, 1), r(0x6090, 2)), (r(0x6091, 1), r(0x6091, 2)))
        except ValueError as exc:
            if isinstance(exc, MasterError):
                raise
            raise MasterError(f"node {node}, scaling, 0x6076..0x6091: {exc}") from None
        self.scaling[node] = sc
        self._nm_per[i] = 1e6 / sc.rated_torque_mnm
        try:  # the drive faults beyond its maximum speed; twice that is no measurement
            vlim = 2.0 * float(self.dictionaries[node].default(0x2020, 1))
        except (KeyError, TypeError, ValueError):
            vlim = math.inf
        self._tpdo.set_scaling(i, sc, vlim)
        w = self.sdo_write
        # CiA 301: 0x1019 changes only while 0x1006 is 0
        w(node, 0x1006, 0, 0, "configure")
        w(node, 0x1019, 0, cfg.sync_overflow, "configure")
        w(node, 0x1006, 0, round(cfg.cycle * 1e6), "configure")
        if not cfg.sync_watchdog:
            w(node, 0x2031, 0, 0, "configure")
        elif cfg.sync_watchdog_periods is not None:
            w(node, 0x2031, 0, max(1, round(cfg.sync_watchdog_periods * 10)), "configure")
        w(node, 0x1017, 0, cfg.heartbeat_ms, "configure")
        # a quick stop ramps down on the drive's quick-stop torque, then disables (never assumed)
        w(node, 0x605A, 0, QuickStop.QUICK_STOP_RAMP, "configure")
        if (0x2050, 2) in self.dictionaries[node].entries:
            # the holding brake lets go only once every drive follows the cycle's torques
            # (the last one's TPDO2 reports it up to its inhibit time later)
            w(node, 0x2050, 2, BRAKE_RELEASE_MS, "configure")
        layouts = map_pdos(node, i, self.dictionaries[node], w, self.csp, cfg.truth_pdo,
                           cfg.rpdo_deadline_ms, self._rpdo[i], self._tpdo1, self._tpdo2,
                           self._tpdo3)
        w(node, 0x6060, 0, cfg.mode, "mode")
        shown = self.sdo_read(node, 0x6061, 0, "mode")
        if shown != cfg.mode:
            raise MasterError(f"{self._sdo.what(node, 0x6061, 0, 'mode')}: shows {shown}, not "
                              f"the mode {cfg.mode} written to 0x6060")
        return layouts

    def _leave_disabled(self) -> None:
        """After a failed start-up: every drive disabled (best effort, never raises)."""
        link = self._link
        try:
            if self._walk.phase != OFF:
                self._walk.disable_all()
                self._walk.phase = DISABLED
                self._send_rpdos()
                link.tx(self._syncp.next())
                link.drain()
            link.send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, 0)))
            link.drain()
        except Exception:  # the failure being reported matters more than this one
            log.exception("fieldbus: disabling the drives after a failed start-up")
        self._walk.phase = OFF

    # ------------------------------------------------------------------ health and state
    def state(self, node: int) -> State | None:
        return self._state[self._index[node]]

    def health(self) -> Cause | None:
        """None while all is well, else the first cause seen (latched until ``enable``)."""
        return self._latch.cause

    def bus_counts(self) -> dict[str, object]:
        """The frames that could not be the drives' since the start (status): per node (in the
        order of ``nodes``) the TPDO1s not used as implausible or duplicate, the boot-ups of a
        node that went on sending, the contradicting heartbeats, the TPDO1s with a SYNC counter
        never sent; the foreign SYNCs; and the stale TPDO1s (an earlier SYNC's, not used: the
        drive's own, late, no spoof sign). Any thread (copies of lists of ints)."""
        return {"nodes": list(self.nodes), "implausible": list(self.implausible),
                "duplicate": list(self.duplicate), "spoofed_boot": list(self.spoofed_boot),
                "heartbeat": list(self.hb_contradiction),
                "unsent_counter": list(self.unsent_counter), "foreign_sync": self.foreign_sync,
                "stale": list(self.stale)}

    def bus_report(self) -> list[tuple[str, int | None, int, int]]:
        """What was counted since the last call: (what, node or None for SYNC, count since,
        total) per counter that changed (BUS_COUNTERS, "foreign_sync"); empty if nothing. For
        the cycle's once-a-second ``bus_spoof`` events; O(nodes), allocates only the list."""
        out: list[tuple[str, int | None, int, int]] = []
        for what, counts in (("implausible", self.implausible), ("duplicate", self.duplicate),
                             ("spoofed_boot", self.spoofed_boot),
                             ("heartbeat", self.hb_contradiction),
                             ("unsent_counter", self.unsent_counter), ("stale", self.stale)):
            seen = self._reported[what]
            for i, c in enumerate(counts):
                if c != seen[i]:
                    out.append((what, self.nodes[i], c - seen[i], c))
                    seen[i] = c
        c = self.foreign_sync
        if c != self._reported_sync:
            out.append(("foreign_sync", None, c - self._reported_sync, c))
            self._reported_sync = c
        return out

    @property
    def enabled(self) -> bool:
        """Every drive in OPERATION ENABLED and following the targets sent."""
        if self._walk.phase != ENABLED:  # from the walk's phase and states: every cycle asks
            return False
        for st in self._state:
            if st is not State.OPERATION_ENABLED:
                return False
        return True

    @property
    def disabled(self) -> bool:
        """Every drive's power stage off as far as the statuswords say (a quick stop's ramps
        ended, their holding brakes engaged), or nothing started."""
        phase = self._walk.phase
        return phase == DISABLED or phase == OFF

    def drive_states(self) -> tuple[str, ...]:
        """The CiA-402 state per node from its last statusword; "UNKNOWN (heartbeat lost)"
        for a node whose heartbeat is lost (its last statusword says nothing any more)."""
        lost = self._hb.lost
        return tuple("UNKNOWN (heartbeat lost)" if lost[i] else label(s)
                     for i, s in enumerate(self._state))

    def quick_stop(self) -> None:
        """CiA-402 quick stop on every axis, then disable voltage; carried by the next RPDOs."""
        self._walk.quick_stop(self._syncp.k)

    def enable(self) -> None:
        """Fault reset, re-configuration of drives that booted again, the walk to OPERATION
        ENABLED, progressing with each ``sync``. Never raises: a failure becomes the cause,
        and ``enable_error`` too (None when the part done here succeeded)."""
        self.enable_error = None
        phase = self._walk.phase
        latch = self._latch
        if phase == OFF or phase == ENABLING or (latch.cause is None and self.enabled):
            return
        latch.cause = None
        boot_k = self._boots.boot_k
        for i in range(len(self.nodes)):
            self._tpdo.miss_run[i] = 0
            if boot_k[i] >= 0:  # not yet judged: taken for a restart (re-configured)
                self._restarted(i)
        latch.cause = None
        self._configuring = True
        rebooted = self._boots.rebooted
        current: int | None = None
        try:
            for current in sorted(rebooted):
                # PRE-OPERATIONAL first: a drive taken for restarted that was not (a boot-up
                # spoofed or glitched) is still OPERATIONAL, where its PDOs cannot be re-mapped
                self._link.send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, current)))
                self._identify(current)
                self._configure(current)
                self._link.send(NMT, bytes((NmtCommand.START, current)))
                rebooted.discard(current)
                self._hb.heard(self._index[current], self.now())
        except MasterError as exc:
            self.enable_error = str(exc)
            latch.cause = Cause(CauseKind.ENABLE_FAILED, self.enable_error, node=current)
            return
        finally:
            self._configuring = False
        self._walk.begin(self._syncp.k)

    # ------------------------------------------------------------------ the cycle
    def book_pending(self) -> None:
        """Handle every frame already received, without waiting: between cycles, so that
        the next :meth:`sync` sends its SYNC at once (on a bus that echoes a sender's frames,
        udp_multicast, the RPDOs just sent come back here). Bounded by the socket's backlog."""
        handle = self._handle
        recv = self._link.recv
        while (msg := recv(0.0)) is not None:
            handle(msg)

    def sync(self) -> tuple[list[float], list[float]]:
        """SYNC out, then the TPDO1s: (q, qd) of every node in SI (lists updated in place).

        A node whose TPDO1 does not come in time keeps its previous values (``fresh`` False
        for it, ``missed`` counts it). Then the health checks and the walks' next step.
        """
        self.book_pending()  # late frames of the last cycle first (mostly done in idle())
        handle = self._handle
        link = self._link
        recv = link.recv
        fresh = self.fresh
        true_fresh = self._true_fresh
        self._tpdo.next_sync()
        if self.config.truth_pdo:
            for i in range(len(true_fresh)):
                true_fresh[i] = False
        syncp = self._syncp
        syncp.k += 1
        link.tx(syncp.next())
        if link.pump is not None:
            link.pump()
            while (msg := recv(0.0)) is not None:
                handle(msg)
        else:
            end = time.monotonic() + self._tpdo_wait
            while ((not all(fresh) or not all(true_fresh))
                   and (left := end - time.monotonic()) > 0):
                msg = recv(left)
                if msg is not None:
                    handle(msg)
        self._check()
        self._walk.advance(syncp.k)
        return self.q, self.qd

    def _check(self) -> None:
        """Per cycle: boot-ups judged, TPDO1s missing in a row, heartbeats (O(nodes), no
        allocation when well)."""
        walk = self._walk
        limit = self.config.max_missed
        watching = walk.phase != OFF
        k = self._syncp.k
        # During the first walk to OPERATION ENABLED the drives carry zero torque and a cold
        # drive process may answer its first SYNCs late: there a TPDO1 run is a cause only
        # after enable_grace (a drive that stays silent is still found within it).
        if walk.phase != ENABLED and k < walk.grace_end:
            limit = max(limit, math.ceil(self.config.enable_grace / self.config.cycle - 1e-9))
        hb = self._hb
        now = self.now() if hb.limit and watching else 0.0
        for i, kb in enumerate(self._boots.boot_k):
            if kb >= 0 and k - kb >= BOOT_WINDOW:
                self._restarted(i)
        self._tpdo.check(limit, watching)
        if hb.limit and watching:
            hb.check(now, self._state)

    @property
    def torque_quantum(self) -> tuple[float, ...]:
        """N m per unit of the RPDO's target torque, per node (from 0x6076 read at start-up)."""
        return tuple(1.0 / x if x > 0.0 else 0.0 for x in self._nm_per)

    def send_torques(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        """CST: RPDO1 to every node, its controlword + torque (N m -> per mille of 0x6076).

        Takes effect at the drives' next SYNC. A non-finite torque is sent as 0; so is every
        torque while the drives are not all enabled (a walk or a stop in progress).
        """
        target = self._target
        if self._walk.phase == ENABLED and not self.csp:
            nm_per = self._nm_per
            for i in range(len(target)):
                x = tau[i] * nm_per[i]
                target[i] = (0 if x != x else 32767 if x >= 32767 else -32768 if x <= -32768
                             else round(x))
        self._send_rpdos()

    def send_positions(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        """CSP: RPDO2 to every node, its controlword + target position (rad -> counts).

        Takes effect at the drives' next SYNC, where each drive's cascade (gains 0x2010) closes
        the loop on its own sensors. A non-finite target holds the last position measured; so
        does every target while the drives are not all enabled.
        """
        if not self.csp:
            raise RuntimeError("send_positions: the master runs mode CST (MasterConfig.mode)")
        target = self._target
        if self._walk.phase == ENABLED:
            f = self._tpdo.pos_f
            pos_raw = self._tpdo.pos_raw
            for i in range(len(target)):
                x = q_ref[i] / f[i]
                target[i] = (pos_raw[i] if x != x else INT32_MAX if x >= INT32_MAX
                             else -INT32_MAX - 1 if x <= -INT32_MAX - 1 else round(x))
        self._send_rpdos()

    def _send_rpdos(self) -> None:
        st = self._rpdo_st
        cw = self._walk.cw
        target = self._target
        if self._walk.phase != ENABLED:  # nothing is controlled: no torque, hold where it is
            hold = self._tpdo.pos_raw if self.csp else None
            for i in range(len(target)):
                target[i] = hold[i] if hold is not None else 0
        tx = self._link.tx
        for i, msg in enumerate(self._rpdo):
            st.pack_into(msg.data, 0, cw[i], target[i])
            tx(msg)

    def shutdown(self) -> None:
        """Drives still enabled (the cycle did not stop them): a CiA-402 quick stop, its ramp
        (0x605A quick stop ramp, the drive's quick-stop torque) followed cycle by cycle for at
        most SHUTDOWN_RAMP_S; then zero torque, disable voltage (drives to SWITCH ON DISABLED,
        their holding brakes engaged), one cycle, then NMT pre-operational."""
        walk = self._walk
        if walk.phase == OFF and not self._tpdo1:
            return
        if walk.phase in (ENABLING, ENABLED, STOPPING):
            self.quick_stop()
            period = self.config.cycle
            pace = 0.8 * period  # a little early: the drives' SYNC watchdog keeps its margin
            t_next = time.monotonic()
            for _ in range(math.ceil(SHUTDOWN_RAMP_S / pace)):
                if walk.phase != STOPPING:
                    break
                self._send_rpdos()
                self.sync()
                if self._link.pump is None:  # the drives' SYNC rate (their SYNC watchdog)
                    t_next += pace
                    time.sleep(max(0.0, t_next - time.monotonic()))
        walk.disable_all()
        walk.phase = DISABLED
        self._send_rpdos()
        self.sync()
        walk.phase = OFF
        self._link.send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, 0)))
        self._link.drain()
