"""A minimal CiA-402 master for the service: boots the drives, configures them, runs the cycle.

Owns the master side of the bus contract (docs/design.md "CAN"): NMT boot of the nodes, a small
expedited SDO client, the start-up checks (every node boots once, is the device the EDS
describes), reading the scaling (0x6076, 0x608F, 0x6090, 0x6091) at start-up and never assuming
it, writing the cycle period it runs at (0x1006), mapping the PDOs from the EDS (CST: RPDO1
controlword + target torque; CSP: RPDO2 controlword + target position; TPDO1, TPDO2), the walk
to OPERATION ENABLED, then per cycle: SYNC out with its CiA-301 counter (1..``sync_overflow``,
written to each drive's 0x1019 at start-up), the TPDO1s in (positions and velocities in SI),
the RPDOs out (torques in SI converted to per mille, or positions to counts). It prints the bus
load of the configured cycle at start-up. One master per bus: before it sends anything it
listens (OTHER_MASTER_LISTEN_S, at least 3 cycles) for frames only a master sends and
refuses to start naming them. It writes the quick stop option (0x605A: the ramp, then SWITCH ON
DISABLED) and the drives' holding-brake release delay (0x2050:02, where the EDS has it).
:meth:`Cia402Master.shutdown` follows a quick stop's ramp before it disables.

Drive health, watched every cycle at O(frames): heartbeat consumer for every node (loss after
``heartbeat_factor`` x the producer time, on the master's own time base: the SYNC count in
lockstep with a pump, CLOCK_MONOTONIC otherwise, never the controller's clock), TPDO2
statusword, EMCY, TPDO1 freshness (``max_missed`` in a row), boot-up of a node that restarted.
The first cause is latched in :meth:`Cia402Master.health` until :meth:`Cia402Master.enable`.

:meth:`quick_stop` and :meth:`enable` only set the controlwords the next RPDOs carry; the walks
progress in :meth:`sync` from the statuswords. One blocking part, by choice: ``enable`` redoes
the SDO configuration of a drive that booted again before its walk, after NMT
pre-operational (so that the re-mapping is allowed whatever state it was left in), a few ms;
it is called when nothing is controlled, the drives quick-stopped or faulted.

A bus that is harder to fool (docs/fieldbus.md "Frames that cannot be the drives'"), a few
comparisons per frame: a boot-up is a restart only if the node then falls silent (a TPDO1 or an
operational heartbeat after it: a spoofed or glitched frame, counted, no stop); a TPDO1 whose
position jumps further than the last one used allows (:func:`accel_bound`) is not used (the
cycle bridges it), nor is one beyond one per SYNC sent; a SYNC this master did not send and
a heartbeat that contradicts the node's PDOs are counted. :meth:`Cia402Master.bus_counts` gives
the counters, :meth:`Cia402Master.bus_report` what changed since it was last asked.

Frames matched to their SYNC: each TPDO1 carries the counter of the SYNC its sample was latched
at (0x2051). Only one of the SYNC just sent is used (``fresh``); one of an earlier SYNC (a drive
answering late, after the next SYNC went out) is ``stale``: counted, not used, the cycle
bridges that node (as for a missing TPDO1), and it pays that SYNC's answer off the node's
debt. One whose counter this master never sent (0: the answer to a SYNC without a counter, a
foreign one; above the overflow value; above the highest counter sent so far) answers no SYNC
of ours: a spoof sign, ``unsent_counter``, not used and not taken as a sign of life. A frame a
whole multiple of ``sync_overflow`` SYNCs late has the current counter: the plausibility bound
is what still stands in its way (at 1 kHz and 240, 240 ms late: a stall the health limits see).

Must not import ``drive_emulator``: the master cannot tell an emulated drive from a real one.
Lockstep: give ``pump`` (e.g. an embedded emulator's ``poll``) and every wait becomes "let the
other side run, then look": deterministic, no sleeps, in one thread. Without ``pump`` the
master waits on the bus in real time, up to its timeouts.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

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
    emcy_text,
)
from protocol.cia402 import Command, Mode, QuickStop, State, command_word, decode_state, path_to
from protocol.eds import Dictionary, load_dictionary
from protocol.pdo import (
    RPDO_COMM,
    RPDO_MAP,
    TPDO_COMM,
    TPDO_MAP,
    Codec,
    PdoLayout,
    compile_codec,
    layout_from_dictionary,
)
from protocol.scaling import INT32_MAX, Scaling

__all__ = ["MasterConfig", "MasterError", "Cia402Master", "DriveFault", "FrameTap",
           "accel_bound", "BUS_COUNTERS"]

log = logging.getLogger(__name__)
#: s of TPDO1s missing in a row tolerated while the drives are walked to OPERATION ENABLED
ENABLE_GRACE_S = 0.05
_EMCY = struct.Struct("<HB5s")
_SDO_HEAD = struct.Struct("<BHB")

#: TPDO1 plausibility: encoder counts added to the bound (quantisation, noise, a late latch).
PLAUSIBLE_COUNTS = 8
#: ... and the factor on the torque-limited acceleration (Coriolis, model error, another plant).
PLAUSIBLE_ACCEL_FACTOR = 2.0
#: SYNC intervals after a boot-up's own in which a TPDO1 or an operational heartbeat of the
#: node shows it did not restart (a real restart is pre-operational: no TPDO, heartbeat 0x7F).
BOOT_WINDOW = 2
#: Periods the TPDO1 bound may add for answers received since the last one used, beyond the
#: SYNC intervals (a drive answering a backlog of SYNCs in a burst)
RX_SLACK = 8
#: s listened before the NMT reset for another master's frames (at least 3 SYNC periods)
OTHER_MASTER_LISTEN_S = 0.05
#: s a shut-down waits for the quick stop's ramp before disabling anyway
#: ms a drive's holding brake (EDS 0x2050:02) stays engaged after OPERATION ENABLED: every
#: drive enabled and the cycle's first torques (the pose's hold) applied before it lets go
BRAKE_RELEASE_MS = 50
SHUTDOWN_RAMP_S = 0.5
#: What :meth:`Cia402Master.bus_counts` counts per node (key: what is counted), besides
#: ``foreign_sync`` (SYNCs this master did not send, for the whole bus).
BUS_COUNTERS = ("implausible", "duplicate", "spoofed_boot", "heartbeat", "unsent_counter",
                "stale")

#: Called for every frame sent and received: (CLOCK_MONOTONIC s, arbitration id, data, is_rx).
FrameTap = Callable[[float, int, bytes, bool], None]

# Phases of the master (what the controlwords of the next RPDOs do).
_OFF, _ENABLING, _ENABLED, _STOPPING, _DISABLED = range(5)
_CW_QUICK_STOP = command_word(Command.QUICK_STOP)
_CW_DISABLE = command_word(Command.DISABLE_VOLTAGE)
_UNPOWERED = (State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON, State.FAULT,
              State.READY_TO_SWITCH_ON)


def _label(state: State | None) -> str:
    return state.label if state is not None else "UNKNOWN"


def _bus_echoes(bus: can.BusABC) -> bool:
    """The bus hands a sender its own frames back: python-can's udp_multicast always (IP
    multicast loop), the others with receive_own_messages (virtual keeps it as an attribute)."""
    return type(bus).__name__ == "UdpMulticastBus" or getattr(
        bus, "receive_own_messages", False) is True


def accel_bound(tau_max: Sequence[float], params: object | None = None) -> tuple[float, ...]:
    """The largest |qdd_i| (rad/s^2) the gimbal can have with |tau_j| <= ``tau_max[j]`` (N m),
    over a grid of the poses that matter (q2, q3; the mass matrix does not depend on q1):
    max over q of (|M(q)^-1| tau_max + |M(q)^-1 g(q)|)_i, times PLAUSIBLE_ACCEL_FACTOR. From
    gimbal_rt.model (``params``: its GimbalParams, None for the defaults), imported here only."""
    from gimbal_rt.model.dynamics import gravity_torque, mass_matrix
    from gimbal_rt.model.params import GimbalParams

    p = params if isinstance(params, GimbalParams) else None
    tau: NDArray[np.float64] = np.abs(np.asarray(tau_max, dtype=np.float64))
    best: NDArray[np.float64] = np.zeros(3)
    grid = np.linspace(-math.pi, math.pi, 25)
    for q2 in grid:
        for q3 in grid:
            q = (0.0, float(q2), float(q3))
            m_inv = np.asarray(np.linalg.inv(mass_matrix(q, p)), dtype=np.float64)
            g: NDArray[np.float64] = np.asarray(gravity_torque(q, p), dtype=np.float64)
            best = np.maximum(best, np.abs(m_inv).dot(tau) + np.abs(m_inv.dot(g)))
    return tuple(float(x) * PLAUSIBLE_ACCEL_FACTOR for x in best)


@functools.lru_cache(maxsize=8)
def _accel_bound_cached(tau_max: tuple[float, ...]) -> tuple[float, ...]:
    return accel_bound(tau_max)


class MasterError(ValueError):
    """The drives could not be brought up or answered wrongly; the message names node, step and
    object. A ValueError: a user-caused failure (wiring, node ids, drives off), so the CLI turns
    it into one line on stderr and exit code 2. ``abort``: the SDO abort code, if that was it."""

    def __init__(self, message: str, abort: int | None = None) -> None:
        super().__init__(message)
        self.abort = abort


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
        self._pump = pump
        self._report = report
        self._clock = clock
        self.nodes = cfg.nodes
        n = len(cfg.nodes)
        self._index = {node: i for i, node in enumerate(cfg.nodes)}
        self.dictionaries: dict[int, Dictionary] = {x: load_dictionary(x) for x in cfg.nodes}
        self.scaling: dict[int, Scaling] = {}
        self.csp = cfg.mode == Mode.CSP
        self.statusword = [0] * n
        self.torque_actual = [0] * n  # per mille of 0x6076 (TPDO2)
        self.tau_actual = [0.0] * n  # N m (TPDO2: on change, at most every inhibit time)
        self.faults: deque[DriveFault] = deque(maxlen=256)
        self.booted: set[int] = set()
        self.q = [0.0] * n
        self.qd = [0.0] * n
        self.fresh = [False] * n  # TPDO1 of this cycle received
        self.q_true = [math.nan] * n  # simulated true position (TPDO3, truth_pdo only)
        self._true_fresh = [not cfg.truth_pdo] * n
        self.missed = 0  # TPDO1s that did not arrive in their cycle
        self.k = 0  # SYNCs sent
        self.load: BusLoad | None = None
        #: Called for every frame sent and received (the MCAP /can/frames channel); O(1).
        self.frame_tap: FrameTap | None = None
        self._sync = can.Message(arbitration_id=SYNC, data=bytearray(1), is_extended_id=False)
        self._cnt = 0  # counter of the last SYNC sent (1..sync_overflow; 0: none yet)
        self._cnt_top = 0  # the highest counter sent so far (sync_overflow once it wrapped)
        self._overflow = cfg.sync_overflow
        self._rpdo_st = struct.Struct("<Hi" if self.csp else "<Hh")
        self._rpdo = [can.Message(arbitration_id=(0x300 if self.csp else 0x200) + x,
                                  data=bytearray(self._rpdo_st.size), is_extended_id=False)
                      for x in cfg.nodes]
        # The ids this master sends (NMT, SYNC, SDO requests, RPDOs): a frame with one of them
        # coming back is the bus's echo of our own (udp_multicast delivers every frame to its
        # sender too; SocketCAN does not), not the drives' traffic, and is not tapped (the log
        # has it once, as sent).
        self._own_ids = frozenset([NMT, SYNC, *(SDO_RX + x for x in cfg.nodes),
                                   *(m.arbitration_id for m in self._rpdo)])
        self._tpdo1: dict[int, tuple[int, Codec]] = {}
        self._tpdo2: dict[int, tuple[int, Codec]] = {}
        self._tpdo3: dict[int, tuple[int, Codec]] = {}
        self._pos_f = [0.0] * n
        self._vel_f = [0.0] * n
        self._nm_per = [0.0] * n
        self._pos_raw = [0] * n  # last position actual, counts (CSP hold target)
        self._target = [0] * n  # per mille (CST) or counts (CSP) the next RPDOs carry
        self._cw = [0] * n  # controlword each RPDO carries
        self._state: list[State | None] = [None] * n
        self._phase = _OFF
        self._cause: str | None = None
        self._miss_run = [0] * n
        self._grace_end = -1  # cycle until which the first walk tolerates late TPDO1s
        self._hb_t = [0.0] * n
        self._hb_lost = [False] * n  # heartbeat lost (until the next one): state unknown
        self._hb_limit = cfg.heartbeat_factor * cfg.heartbeat_ms * 1e-3
        self._rebooted: set[int] = set()
        self._boots = [0] * n  # boot-ups counted during start-up (duplicates)
        self._stray_sdo = [0] * n  # SDO answers nobody waited for (duplicates)
        self._walk_end = 0
        self._tpdo_wait = (cfg.tpdo_timeout if cfg.tpdo_timeout is not None
                           else 0.5 * cfg.cycle)
        self.tx_errors = 0
        # Frames that cannot be the drives' (module docstring), counted per node.
        self.implausible = [0] * n  # TPDO1s not used: a jump no torque could make
        self.duplicate = [0] * n  # TPDO1s beyond one per SYNC (not used)
        self.spoofed_boot = [0] * n  # boot-ups of a node that went on sending (not restarts)
        self.hb_contradiction = [0] * n  # heartbeats saying other than the node's PDOs do
        self.foreign_sync = 0  # SYNCs this master did not send
        self.stale = [0] * n  # TPDO1s of an earlier SYNC than the last one sent (not used)
        self.unsent_counter = [0] * n  # TPDO1s with a SYNC counter never sent (not used)
        self._reported = {what: [0] * n for what in BUS_COUNTERS}
        self._reported_sync = 0
        self._acc_k = [-1] * n  # SYNC interval of the last TPDO1 used (-1: none since start)
        self._acc_q = [0.0] * n  # its position (rad)
        self._acc_v = [0.0] * n  # the speed the next one's bound assumes (_set_acc_v)
        self._dt = cfg.cycle
        self._cand_k = [-1] * n  # a TPDO1 not used, of an interval with none used (-1: none)
        self._cand_q = [0.0] * n
        self._cand_qd = [0.0] * n
        self._cand_pos = [0] * n
        self._cand_vq = [0.0] * n
        self._cand_n = [0] * n  # intervals in a row of one such frame each, agreeing
        self._rx_k = [-1] * n  # SYNC interval of the last TPDO1 received, used or not
        # TPDO1s the node owes: +1 per SYNC sent, -1 per TPDO1 used; a TPDO1 when it owes none
        # is a duplicate. At most max_missed + 1 (a lagging drive's backlog: more stops it
        # anyway), and one forgiven per SYNC after one it answered (answers that were lost,
        # not late), so that lost frames do not open the door for good.
        self._owed = [0] * n
        self._owed_max = cfg.max_missed + 1
        self._rx_n = [0] * n  # TPDO1s received since the last one used
        self._boot_k = [-1] * n  # SYNC interval of a boot-up not yet judged (-1: none)
        self._accel = [0.0] * n  # rad/s^2 (0: no check), set at start-up
        self._margin = [0.0] * n  # rad: PLAUSIBLE_COUNTS
        self._vlim = [math.inf] * n  # rad/s: twice the drive's maximum speed 0x2020:01 (EDS)
        self._echoes = _bus_echoes(self.bus)
        self._sync_owed = 0  # own SYNCs whose echo has not come back yet (echoing bus only)
        self._configuring = False  # enable() re-configures a drive: its NMT changes are ours
        #: Why the last enable() failed at once (a re-configuration), None if it did not.
        self.enable_error: str | None = None

    def close(self) -> None:
        if self._own_bus:
            self.bus.shutdown()

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        """The master's own time base (s) for the heartbeat consumer."""
        if self._clock is not None:
            return self._clock()
        if self._pump is not None:
            return self.k * self.config.cycle
        return time.monotonic()

    # ------------------------------------------------------------------ frames
    def _tx(self, msg: can.Message) -> None:
        tap = self.frame_tap
        if tap is not None:
            tap(time.monotonic(), msg.arbitration_id, bytes(msg.data), False)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            if self._cause is None:
                self._cause = f"bus: send of 0x{msg.arbitration_id:03X} failed: {exc}"

    def _send_sync(self) -> None:
        c = self._cnt = 1 if self._cnt >= self._overflow else self._cnt + 1
        if c > self._cnt_top:
            self._cnt_top = c
        self._sync.data[0] = c
        if self._echoes:  # its echo is ours; at most two owed (an echo lost is not a debt)
            self._sync_owed = self._sync_owed + 1 if self._sync_owed < 2 else 2
        self._tx(self._sync)

    def _send(self, cob: int, data: bytes | bytearray) -> None:
        self._tx(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def _recv(self, timeout: float) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            tap = self.frame_tap
            if tap is not None and msg.arbitration_id not in self._own_ids:
                tap(time.monotonic(), msg.arbitration_id, bytes(msg.data), True)
        return msg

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
                    self._on_state(i, decode_state(sw))
            return
        t3 = self._tpdo3.get(cob)
        if t3 is not None:
            i, st = t3
            if len(msg.data) >= st.size:
                self.q_true[i] = st.unpack_from(msg.data)[0]
                self._true_fresh[i] = True
            return
        if cob == SYNC:
            if self._sync_owed > 0:
                self._sync_owed -= 1  # the echo of our own
            else:
                self.foreign_sync += 1
            return
        node = cob & 0x7F
        i = self._index.get(node, -1)
        if i < 0:
            return
        function = cob - node
        if function == HEARTBEAT and len(msg.data) >= 1:
            self._hb_t[i] = self.now()
            self._hb_lost[i] = False
            nmt = msg.data[0] & 0x7F
            if nmt == 0:
                self._on_boot(node, i)
            elif self._phase != _OFF and not self._configuring:
                if nmt == 0x05:  # operational
                    if self._boot_k[i] >= 0:  # after a boot-up: it did not restart
                        self._boot_k[i] = -1
                        self.spoofed_boot[i] += 1
                elif nmt not in (0x04, 0x7F) or (self._rx_k[i] >= 0
                                                 and self.k - self._rx_k[i] <= 1):
                    # not a state, or stopped / pre-operational while its TPDO1s flow
                    self.hb_contradiction[i] += 1
        elif function == EMCY and len(msg.data) == 8:
            code, reg, data = _EMCY.unpack(msg.data)
            self.faults.append(DriveFault(node, code, reg, data))
            log.warning("fieldbus: node %d EMCY 0x%04X register 0x%02X", node, code, reg)
            if code and self._phase in (_ENABLED, _STOPPING) and self._cause is None:
                self._cause = (f"node {node}: EMCY 0x{code:04X} ({emcy_text(code)}), "
                               f"error register 0x{reg:02X}")
        elif function == SDO_TX:
            self._stray_sdo[i] += 1

    def _on_boot(self, node: int, i: int) -> None:
        self.booted.add(node)
        self._boots[i] += 1
        if self._phase != _OFF and not self._configuring and self._boot_k[i] < 0:
            # judged by what the node does next (_check): a restarted drive falls silent
            self._boot_k[i] = self.k

    def _restarted(self, i: int) -> None:
        """A boot-up, then neither TPDO1 nor an operational heartbeat: the drive restarted, its
        configuration is gone (enable() redoes it)."""
        self._boot_k[i] = -1
        node = self.nodes[i]
        self._rebooted.add(node)
        self._state[i] = None
        self._acc_k[i] = -1  # its measurements start afresh
        self._cand_k[i] = -1
        if self._cause is None:
            self._cause = f"node {node}: boot-up seen (the drive restarted)"

    def _on_tpdo1(self, i: int, pos: int, vel: int, cnt: int) -> None:
        """A TPDO1: used (``q``, ``qd``, ``fresh``) if it answers the SYNC just sent (its
        counter ``cnt``), the node owes one (one per SYNC) and it is plausible after the last
        one used (docs/fieldbus.md), else counted and dropped (stale: an earlier SYNC's). The
        dropped ones of intervals where nothing was used are a candidate track: two intervals
        in a row of one frame each that agree with each other are the drive's own sensor that
        moved (a sensor fault, the FTC's business), and :meth:`_check` uses the second."""
        if cnt != self._cnt and (cnt == 0 or cnt > self._cnt_top):
            self.unsent_counter[i] += 1  # answers no SYNC of ours: no sign of life either
            return
        k = self.k
        self._rx_k[i] = k
        if self._boot_k[i] >= 0:  # it answers SYNCs after its boot-up: it did not restart
            self._boot_k[i] = -1
            self.spoofed_boot[i] += 1
        if cnt != self._cnt:
            self.stale[i] += 1
            if self._owed[i] > 1:  # that SYNC's answer came, late; this one's is still owed
                self._owed[i] -= 1
            return
        rx_n = self._rx_n
        r = rx_n[i] = rx_n[i] + 1
        owed = self._owed
        if owed[i] <= 0:  # the drive answers each SYNC once: this one answers none
            self.duplicate[i] += 1
            return
        q = pos * self._pos_f[i]
        qd = vel * self._vel_f[i]
        ka = self._acc_k[i]
        # Periods since the last one used: the SYNC intervals, or more when its answers come
        # in a burst (a lagging drive: each answer in order is one period on), at most
        # RX_SLACK more (a flood of frames must not widen the bound without end).
        n = k - ka
        if r > n:
            n = r if r < n + RX_SLACK else n + RX_SLACK
        if n < 1:
            n = 1
        t = n * self._dt
        if ka >= 0:
            q0 = self._acc_q[i]
            if self._accel[i] and not self._plausible(i, q, qd, q0, self._acc_v[i], n):
                self._reject(i, k, q, qd, pos)
                return
            w = (q - q0) / t
        else:
            w = 0.0
        self._set_acc_v(i, qd, w)
        self.qd[i] = qd
        self._accept(i, k, q, pos)

    def _set_acc_v(self, i: int, qd: float, vq: float) -> None:
        """The speed the next TPDO1's bound assumes: the larger of the velocity reported and
        the one of the last two positions (a velocity sensor fault must not narrow it), capped
        at the speed bound."""
        v = qd if qd >= 0.0 else -qd
        w = vq if vq >= 0.0 else -vq
        if w > v:
            v = w
        vlim = self._vlim[i]
        self._acc_v[i] = v if v < vlim else vlim

    def _reject(self, i: int, k: int, q: float, qd: float, pos: int) -> None:
        """A TPDO1 not used (implausible): counted, and the candidate track it may start or
        continue (see _on_tpdo1)."""
        self.implausible[i] += 1
        kc = self._cand_k[i]
        if kc == k:  # two in one interval: at least one is not the drive's
            self._cand_n[i] = 0
        elif kc == k - 1 and self._cand_n[i] and self._plausible(
                i, q, qd, self._cand_q[i], abs(self._cand_qd[i]), 1):
            self._cand_n[i] += 1
            self._cand_vq[i] = (q - self._cand_q[i]) / self._dt
        else:
            self._cand_n[i] = 1
        self._cand_k[i] = k
        self._cand_q[i] = q
        self._cand_qd[i] = qd
        self._cand_pos[i] = pos

    def _retrack(self, i: int) -> None:
        """The candidate track is the drive's (see _on_tpdo1): its last frame is this SYNC's."""
        k = self.k
        q = self._cand_q[i]
        qd = self.qd[i] = self._cand_qd[i]
        self._set_acc_v(i, qd, self._cand_vq[i])  # along the new track, not across the jump
        self._cand_n[i] = 0
        self._accept(i, k, q, self._cand_pos[i])

    def _accept(self, i: int, k: int, q: float, pos: int) -> None:
        """Node ``i``'s position of SYNC ``k`` is used: the next TPDO1 is checked from it."""
        self._cand_k[i] = -1
        self._owed[i] -= 1
        self._rx_n[i] = 0
        self._acc_k[i] = k
        self._acc_q[i] = q
        self._pos_raw[i] = pos
        self.q[i] = q
        self.fresh[i] = True

    def _plausible(self, i: int, q: float, qd: float, q0: float, v0: float, n: int) -> bool:
        """|q - q0| <= v0 t + a_max t^2 / 2 + PLAUSIBLE_COUNTS counts over t = n periods (v0
        capped at the speed bound), and |qd| within the speed bound."""
        vlim = self._vlim[i]
        if not -vlim <= qd <= vlim:
            return False
        t = n * self._dt
        v = v0 if v0 < vlim else vlim
        dq = q - q0
        return -(bound := v * t + 0.5 * self._accel[i] * t * t + self._margin[i]) <= dq <= bound

    def _on_state(self, i: int, st: State | None) -> None:
        self._state[i] = st
        if (self._phase == _ENABLED and st is not State.OPERATION_ENABLED
                and self._cause is None):
            label = st.label if st is not None else "an unknown state"
            self._cause = (f"node {self.nodes[i]}: drive left OPERATION ENABLED ({label}, "
                           f"statusword 0x{self.statusword[i]:04X})")

    def _wait(self, pred: Callable[[can.Message], bool], what: str,
              timeout: float | None = None) -> can.Message:
        """The first frame matching ``pred`` (others are booked on the way); MasterError if none."""
        if self._pump is not None:
            self._pump()
            while (msg := self._recv(0.0)) is not None:
                if pred(msg):
                    return msg
                self._handle(msg)
            raise MasterError(f"{what}: no answer (lockstep: the drive did not answer)")
        limit = self.config.timeout if timeout is None else timeout
        end = time.monotonic() + limit
        while (left := end - time.monotonic()) > 0:
            msg = self._recv(left)
            if msg is None:
                break
            if pred(msg):
                return msg
            self._handle(msg)
        raise MasterError(f"{what}: no answer within {limit:g} s")

    def _listen(self, seconds: float) -> None:
        """Book every frame for ``seconds`` (lockstep: what is there now)."""
        if self._pump is not None:
            self._pump()
            while (msg := self._recv(0.0)) is not None:
                self._handle(msg)
            return
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = self._recv(left)
            if msg is not None:
                self._handle(msg)

    def _drain(self) -> None:
        if self._pump is not None:
            self._pump()
        while (msg := self._recv(0.0)) is not None:
            self._handle(msg)

    # ------------------------------------------------------------------ SDO client
    def _what(self, node: int, index: int, sub: int, step: str) -> str:
        try:
            name = self.dictionaries[node].entry(index, sub).name
        except KeyError:
            name = "not in the EDS"
        return f"node {node}, {step}, 0x{index:04X}:{sub:02X} {name}"

    def _sdo(self, node: int, request: bytes, index: int, sub: int, step: str) -> bytes:
        what = self._what(node, index, sub, step)
        self._send(SDO_RX + node, request)
        cob = SDO_TX + node
        r = self._wait(lambda m: m.arbitration_id == cob, what)
        data = bytes(r.data)
        if len(data) != 8:
            raise MasterError(f"{what}: SDO answer of {len(data)} bytes (CiA 301: 8)")
        if data[0] == 0x80 or data[0] >> 5 in (2, 3):
            _c, idx, sx = _SDO_HEAD.unpack_from(data)
            if (idx, sx) != (index, sub):
                raise MasterError(
                    f"{what}: an SDO answer for 0x{idx:04X}:{sx:02X} came instead: two devices "
                    f"answer as node {node}, or a late answer to an earlier request")
        if data[0] == 0x80:
            code = struct.unpack_from("<I", data, 4)[0]
            try:
                text = ABORT_TEXT[Abort(code)]
            except ValueError:
                text = "unknown abort code"
            raise MasterError(f"{what}: SDO abort 0x{code:08X} ({text})", abort=code)
        return data

    def sdo_read(self, node: int, index: int, sub: int, step: str = "read") -> int:
        entry = self.dictionaries[node].entry(index, sub)
        data = self._sdo(node, bytes((0x40,)) + _SDO_HEAD.pack(0, index, sub)[1:] + bytes(4),
                         index, sub, step)
        if data[0] & 0xE3 != 0x43:
            raise MasterError(f"{self._what(node, index, sub, step)}: not an expedited upload "
                              f"(command byte 0x{data[0]:02X})")
        size = 4 - ((data[0] >> 2) & 3)
        value = entry.dtype.decode(data[4:4 + size])
        if not isinstance(value, int):
            raise MasterError(f"{self._what(node, index, sub, step)}: not an integer")
        return value

    def sdo_write(self, node: int, index: int, sub: int, value: int, step: str = "write") -> None:
        entry = self.dictionaries[node].entry(index, sub)
        data = entry.dtype.encode(value)
        cs = 0x23 | (4 - len(data)) << 2
        r = self._sdo(node, bytes((cs,)) + _SDO_HEAD.pack(0, index, sub)[1:]
                      + data.ljust(4, b"\0"), index, sub, step)
        if r[0] != 0x60:
            raise MasterError(f"{self._what(node, index, sub, step)}: unexpected SDO answer "
                              f"(command byte 0x{r[0]:02X})")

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
        self._no_other_master()
        try:
            return self._start(enable)
        except MasterError:
            self._leave_disabled()
            raise

    def _start(self, enable: bool = True) -> BusLoad:
        cfg = self.config
        self._boot()
        layouts: list[PdoLayout] = []
        for node in self.nodes:
            self._identify(node)
        self._check_duplicates("identify", "0x1000:00 Device type",
                               "SDO answers to one request")
        for node in self.nodes:
            layouts = self._configure(node)
        self._set_accel()
        self.load = bus_load(pdo_frame_rates(layouts, len(self.nodes), cfg.cycle,
                                             heartbeat_ms=cfg.heartbeat_ms), cfg.bus.bitrate)
        if self._report is not None:
            self._report(format_load(self.load, f"fieldbus bus load, {cfg.cycle * 1e3:g} ms cycle"))
        self._send(NMT, bytes((NmtCommand.START, 0)))
        now = self.now()
        for i in range(len(self.nodes)):
            self._hb_t[i] = now
            self._cw[i] = _CW_DISABLE
        if not enable:
            self._phase = _DISABLED
            return self.load
        self._begin_walk()
        while self._phase == _ENABLING:
            self._send_rpdos()
            self.sync()
        if self._phase != _ENABLED:
            raise MasterError(self._cause or "enable: the walk to OPERATION ENABLED stopped")
        # What happens between start() and the first cycle is not seen here (a simulation
        # restarting its physics, a brake released): the TPDO1 check starts afresh then.
        for i in range(len(self.nodes)):
            self._acc_k[i] = -1
            self._cand_k[i] = -1
        return self.load

    def _no_other_master(self) -> None:
        """Before this master sends anything: listen max(3 SYNC periods, OTHER_MASTER_LISTEN_S)
        for frames only a master sends (NMT, SYNC, SDO requests and RPDOs to our nodes, the
        RPDO ids from the EDS); every one heard is someone else's (nothing of ours to echo
        yet). MasterError naming what was heard: a second master's NMT reset would quick-stop
        the drives the first one controls."""
        names: dict[int, str] = {NMT: "NMT", SYNC: "SYNC"}
        for node in self.nodes:
            d = self.dictionaries[node]
            names[SDO_RX + node] = f"SDO request to node {node}"
            for comm in (RPDO_COMM, RPDO_COMM + 1):
                try:
                    cob = int(d.default(comm, 1)) & 0x7FF
                except (KeyError, TypeError, ValueError):
                    continue
                names[cob] = f"RPDO to node {node}"
        heard: dict[int, int] = {}
        seconds = max(3.0 * self.config.cycle, OTHER_MASTER_LISTEN_S)
        end = time.monotonic() + seconds
        while True:  # lockstep: what is on the bus now (the pump is the drives', not others')
            left = 0.0 if self._pump is not None else end - time.monotonic()
            msg = self.bus.recv(left if left > 0.0 else 0.0)
            if msg is None:
                if self._pump is not None or time.monotonic() >= end:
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

    def _boot(self) -> None:
        """NMT reset communication; every node must send exactly one boot-up.

        A drive that powers up while the reset goes out sends two (its power-on boot-up, then
        the reset's), as two devices on one node id do: seen twice, the reset is sent once
        more, and only a second count above one is a duplicate node (the drive emulator
        started beside the service, as systemd starts them, tripped the first count)."""
        self._boot_once()
        if any(c > 1 for c in self._boots):
            self._boot_once()
        self._check_duplicates("boot", "boot-up", "boot-ups for one NMT reset communication",
                               self._boots, 1)

    def _boot_once(self) -> None:
        cfg = self.config
        # Frames from before (a boot-up at the drives' power-on, a previous run) are not ours.
        while self.bus.recv(0.0) is not None:
            pass
        for i in range(len(self.nodes)):
            self._boots[i] = 0
            self._stray_sdo[i] = 0
        self.booted.clear()
        self._send(NMT, bytes((NmtCommand.RESET_COMMUNICATION, 0)))
        if self._pump is not None:
            self._drain()
        else:
            end = time.monotonic() + cfg.timeout
            while not self.booted >= set(self.nodes) and (left := end - time.monotonic()) > 0:
                msg = self._recv(left)
                if msg is not None:
                    self._handle(msg)
            self._listen(cfg.dup_window)  # a second device answering as one of ours
        missing = [n for n in self.nodes if n not in self.booted]
        if missing:
            wait = "lockstep: nothing answered" if self._pump is not None else \
                f"within {cfg.timeout:g} s"
            raise MasterError(
                f"node {missing[0]}, boot, 0x{HEARTBEAT + missing[0]:03X} boot-up: none {wait} "
                f"after NMT reset communication (missing: {', '.join(map(str, missing))}; "
                f"is the drive powered, on this bus, with this node id?)")

    def _check_duplicates(self, step: str, obj: str, what: str,
                          counts: list[int] | None = None, expected: int = 0) -> None:
        if counts is None:
            self._listen(self.config.dup_window)
            counts = self._stray_sdo
        for i, node in enumerate(self.nodes):
            if counts[i] > expected:
                raise MasterError(f"node {node}, {step}, {obj}: {counts[i] + (expected == 0)} "
                                  f"{what}: two devices answer as node {node}")

    def _set_accel(self) -> None:
        """The acceleration bound of the TPDO1 check per node (node id = axis)."""
        a = self.config.accel_max
        if a is not None:
            for i in range(len(self._accel)):
                self._accel[i] = a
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
        bound = _accel_bound_cached(tuple(tau))
        for i, node in enumerate(self.nodes):
            self._accel[i] = bound[node - 1] if 1 <= node <= 3 else max(bound)

    def _identify(self, node: int) -> None:
        want = self.dictionaries[node].default(0x1000, 0)
        got = self.sdo_read(node, 0x1000, 0, "identify")
        if got != want:
            raise MasterError(f"{self._what(node, 0x1000, 0, 'identify')}: the device says "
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
        self._pos_f[i] = sc.rad_per_count
        self._vel_f[i] = sc.rad_s_per_unit
        self._nm_per[i] = 1e6 / sc.rated_torque_mnm
        self._margin[i] = PLAUSIBLE_COUNTS * sc.rad_per_count
        try:  # the drive faults beyond its maximum speed; twice that is no measurement
            self._vlim[i] = 2.0 * float(self.dictionaries[node].default(0x2020, 1))
        except (KeyError, TypeError, ValueError):
            self._vlim[i] = math.inf
        self._acc_k[i] = -1
        self._cand_k[i] = -1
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
        layouts = self._map_pdos(node)
        w(node, 0x6060, 0, cfg.mode, "mode")
        shown = self.sdo_read(node, 0x6061, 0, "mode")
        if shown != cfg.mode:
            raise MasterError(f"{self._what(node, 0x6061, 0, 'mode')}: shows {shown}, not the "
                              f"mode {cfg.mode} written to 0x6060")
        return layouts

    def _map_pdos(self, node: int) -> list[PdoLayout]:
        """Write the PDOs as the EDS defines them (the CiA 301 procedure): CST RPDO1 or CSP
        RPDO2 (the other RPDO invalid), TPDO1, TPDO2."""
        d = self.dictionaries[node]
        i = self._index[node]
        w = self.sdo_write
        out = []
        rx_used = 2 if self.csp else 1
        rx_unused = 1 if self.csp else 2
        unused = layout_from_dictionary(d, True, rx_unused)
        w(node, RPDO_COMM + rx_unused - 1, 1, unused.cob_id | COB_INVALID, "map")
        pdos = [(True, rx_used), (False, 1), (False, 2)]
        if self.config.truth_pdo:
            pdos.append((False, 3))
        for receive, number in pdos:
            lay = layout_from_dictionary(d, receive, number)
            if receive or number == 3:
                lay = replace(lay, valid=True)
            comm = (RPDO_COMM if receive else TPDO_COMM) + number - 1
            mapping = (RPDO_MAP if receive else TPDO_MAP) + number - 1
            w(node, comm, 1, lay.cob_id | COB_INVALID, "map")
            w(node, comm, 2, lay.transmission_type, "map")
            if not receive:
                w(node, comm, 3, lay.inhibit_time, "map")
                w(node, comm, 5, lay.event_timer, "map")
            elif self.config.rpdo_deadline_ms:
                w(node, comm, 5, self.config.rpdo_deadline_ms, "map")
            w(node, mapping, 0, 0, "map")
            for k, obj in enumerate(lay.objects, start=1):
                w(node, mapping, k, obj.value, "map")
            w(node, mapping, 0, len(lay.objects), "map")
            w(node, comm, 1, lay.cob_id, "map")
            st = compile_codec(lay.objects, d)
            where = f"node {node}, map, 0x{mapping:04X}"
            if receive:
                want = [0x6040, 0x607A] if self.csp else [0x6040, 0x6071]
                if [o.index for o in lay.objects] != want:
                    raise MasterError(f"{where}: {lay.name} must map controlword + target "
                                      f"{'position' if self.csp else 'torque'} (EDS)")
                self._rpdo[i].arbitration_id = lay.cob_id
            elif number == 1:
                if [o.index for o in lay.objects] != [0x6064, 0x2052, 0x2051]:
                    raise MasterError(f"{where}: TPDO1 must map position actual, velocity "
                                      f"actual (24 bit) + the SYNC counter of the sample")
                self._tpdo1[lay.cob_id] = (i, st)
            elif number == 3:
                if [o.index for o in lay.objects] != [0x2041]:
                    raise MasterError(f"{where}: TPDO3 must map the simulated true position")
                self._tpdo3[lay.cob_id] = (i, st)
            else:
                if [o.index for o in lay.objects] != [0x6041, 0x6077]:
                    raise MasterError(f"{where}: TPDO2 must map statusword + torque actual")
                self._tpdo2[lay.cob_id] = (i, st)
            out.append(lay)
        return out

    def _leave_disabled(self) -> None:
        """After a failed start-up: every drive disabled (best effort, never raises)."""
        try:
            if self._phase != _OFF:
                for i in range(len(self._cw)):
                    self._cw[i] = _CW_DISABLE
                self._phase = _DISABLED
                self._send_rpdos()
                self._send_sync()
                self._drain()
            self._send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, 0)))
            self._drain()
        except Exception:  # the failure being reported matters more than this one
            log.exception("fieldbus: disabling the drives after a failed start-up")
        self._phase = _OFF

    # ------------------------------------------------------------------ health and state
    def state(self, node: int) -> State | None:
        return self._state[self._index[node]]

    def health(self) -> str | None:
        """None while all is well, else the first cause seen (latched until ``enable``)."""
        return self._cause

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
        if self._phase != _ENABLED:
            return False
        for st in self._state:
            if st is not State.OPERATION_ENABLED:
                return False
        return True

    @property
    def disabled(self) -> bool:
        """Every drive's power stage off as far as the statuswords say (a quick stop's ramps
        ended, their holding brakes engaged), or nothing started."""
        return self._phase == _DISABLED or self._phase == _OFF

    def drive_states(self) -> tuple[str, ...]:
        """The CiA-402 state per node from its last statusword; "UNKNOWN (heartbeat lost)"
        for a node whose heartbeat is lost (its last statusword says nothing any more)."""
        lost = self._hb_lost
        return tuple("UNKNOWN (heartbeat lost)" if lost[i] else _label(s)
                     for i, s in enumerate(self._state))

    def quick_stop(self) -> None:
        """CiA-402 quick stop on every axis, then disable voltage; carried by the next RPDOs."""
        if self._phase == _OFF:
            return
        self._phase = _STOPPING
        self._advance()

    def enable(self) -> None:
        """Fault reset, re-configuration of drives that booted again, the walk to OPERATION
        ENABLED, progressing with each ``sync``. Never raises: a failure becomes the cause,
        and ``enable_error`` too (None when the part done here succeeded)."""
        self.enable_error = None
        if self._phase == _OFF or self._phase == _ENABLING or (
                self._cause is None and self.enabled):
            return
        self._cause = None
        for i in range(len(self._miss_run)):
            self._miss_run[i] = 0
            if self._boot_k[i] >= 0:  # not yet judged: taken for a restart (re-configured)
                self._restarted(i)
        self._cause = None
        self._configuring = True
        try:
            for node in sorted(self._rebooted):
                # PRE-OPERATIONAL first: a drive taken for restarted that was not (a boot-up
                # spoofed or glitched) is still OPERATIONAL, where its PDOs cannot be re-mapped
                self._send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, node)))
                self._identify(node)
                self._configure(node)
                self._send(NMT, bytes((NmtCommand.START, node)))
                self._rebooted.discard(node)
                self._hb_t[self._index[node]] = self.now()
        except MasterError as exc:
            self._cause = self.enable_error = str(exc)
            return
        finally:
            self._configuring = False
        self._begin_walk()

    def _begin_walk(self) -> None:
        if self._grace_end < 0:  # the first walk after start-up
            self._grace_end = self.k + math.ceil(self.config.enable_grace / self.config.cycle
                                                 - 1e-9)
        self._phase = _ENABLING
        self._walk_end = self.k + max(1, math.ceil(self.config.enable_timeout
                                                   / self.config.cycle - 1e-9))
        self._advance()

    def _advance(self) -> None:
        """The controlwords of the next RPDOs, from the phase and the latest statuswords."""
        phase = self._phase
        if phase == _ENABLED or phase == _OFF:
            return
        cw = self._cw
        states = self._state
        if phase == _ENABLING and self._cause is not None:
            phase = self._phase = _STOPPING  # a drive lost or restarted during the walk
        if phase == _ENABLING:
            done = True
            for i, st in enumerate(states):
                if st is State.OPERATION_ENABLED:
                    continue
                done = False
                cmd = path_to(st, State.OPERATION_ENABLED) if st is not None else None
                if cmd is Command.FAULT_RESET:
                    # the drive acts on the rising edge of bit 7: low first, then high
                    cw[i] = 0x0000 if cw[i] & 0x80 else 0x0080
                elif cmd is not None:
                    cw[i] = command_word(cmd)
            if done:
                self._phase = _ENABLED
            elif self.k >= self._walk_end:
                bad = [i for i, st in enumerate(states) if st is not State.OPERATION_ENABLED]
                if self._cause is None:
                    i = bad[0]
                    others = "".join(f"; node {self.nodes[j]} {_label(states[j])}"
                                     for j in bad[1:])
                    self._cause = (f"node {self.nodes[i]}, enable, 0x6041:00 Statusword: "
                                   f"{_label(states[i])} (0x{self.statusword[i]:04X}), not "
                                   f"OPERATION ENABLED after {self.config.enable_timeout:g} s"
                                   f"{others}")
                self._phase = _STOPPING
            return
        if phase == _STOPPING:
            all_off = True
            for i, st in enumerate(states):
                if st is State.OPERATION_ENABLED or st is State.QUICK_STOP_ACTIVE:
                    cw[i] = _CW_QUICK_STOP
                    all_off = False
                else:
                    cw[i] = _CW_DISABLE
                    if st is State.SWITCHED_ON or st is State.FAULT_REACTION_ACTIVE:
                        all_off = False
            if all_off:
                self._phase = _DISABLED

    # ------------------------------------------------------------------ the cycle
    def book_pending(self) -> None:
        """Handle every frame already received, without waiting: between cycles, so that
        the next :meth:`sync` sends its SYNC at once (on a bus that echoes a sender's frames,
        udp_multicast, the RPDOs just sent come back here). Bounded by the socket's backlog."""
        handle = self._handle
        recv = self._recv
        while (msg := recv(0.0)) is not None:
            handle(msg)

    def sync(self) -> tuple[list[float], list[float]]:
        """SYNC out, then the TPDO1s: (q, qd) of every node in SI (lists updated in place).

        A node whose TPDO1 does not come in time keeps its previous values (``fresh`` False
        for it, ``missed`` counts it). Then the health checks and the walks' next step.
        """
        self.book_pending()  # late frames of the last cycle first (mostly done in idle())
        handle = self._handle
        recv = self._recv
        fresh = self.fresh
        true_fresh = self._true_fresh
        truth = self.config.truth_pdo
        owed = self._owed
        owed_max = self._owed_max
        run = self._miss_run
        for i in range(len(fresh)):
            fresh[i] = False
            if run[i] == 0 and owed[i] >= 2:
                owed[i] -= 1  # answered last time, still owing more: one lost, forgiven
            if owed[i] < owed_max:
                owed[i] += 1
            if truth:
                true_fresh[i] = False
        self.k += 1
        self._send_sync()
        if self._pump is not None:
            self._pump()
            while (msg := recv(0.0)) is not None:
                handle(msg)
        else:
            end = time.monotonic() + self._tpdo_wait
            while ((not all(fresh) or not all(true_fresh))
                   and (left := end - time.monotonic()) > 0):
                msg = recv(left)
                if msg is not None:
                    handle(msg)
        self._check(fresh)
        self._advance()
        return self.q, self.qd

    def _check(self, fresh: list[bool]) -> None:
        """Per cycle: TPDO1s missing in a row, heartbeats (O(nodes), no allocation when well)."""
        run = self._miss_run
        limit = self.config.max_missed
        watching = self._phase != _OFF
        # During the first walk to OPERATION ENABLED the drives carry zero torque and a cold
        # drive process may answer its first SYNCs late: there a TPDO1 run is a cause only
        # after enable_grace (a drive that stays silent is still found within it).
        if self._phase != _ENABLED and self.k < self._grace_end:
            limit = max(limit, math.ceil(self.config.enable_grace / self.config.cycle - 1e-9))
        hb_limit = self._hb_limit
        now = self.now() if hb_limit and watching else 0.0
        k = self.k
        for i, kb in enumerate(self._boot_k):
            if kb >= 0 and k - kb >= BOOT_WINDOW:
                self._restarted(i)
            if self._cand_n[i] >= 2 and self._cand_k[i] == k and not fresh[i]:
                self._retrack(i)
        for i, ok in enumerate(fresh):
            if ok:
                run[i] = 0
                continue
            self.missed += 1
            run[i] += 1
            if watching and run[i] >= limit and self._cause is None:
                self._cause = f"node {self.nodes[i]}: {run[i]} TPDO1 missing in a row"
        if hb_limit and watching:
            for i, t in enumerate(self._hb_t):
                if now - t <= hb_limit:
                    continue
                if not self._hb_lost[i]:
                    self._hb_lost[i] = True
                    self._state[i] = None  # unknown until it speaks again
                if self._cause is None:
                    self._cause = (f"node {self.nodes[i]}: heartbeat lost (none for "
                                   f"{(now - t) * 1e3:.0f} ms, producer time "
                                   f"{self.config.heartbeat_ms} ms)")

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
        if self._phase == _ENABLED and not self.csp:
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
        if self._phase == _ENABLED:
            f = self._pos_f
            for i in range(len(target)):
                x = q_ref[i] / f[i]
                target[i] = (self._pos_raw[i] if x != x else INT32_MAX if x >= INT32_MAX
                             else -INT32_MAX - 1 if x <= -INT32_MAX - 1 else round(x))
        self._send_rpdos()

    def _send_rpdos(self) -> None:
        st = self._rpdo_st
        cw = self._cw
        target = self._target
        if self._phase != _ENABLED:  # nothing is controlled: no torque, hold where it is
            hold = self._pos_raw if self.csp else None
            for i in range(len(target)):
                target[i] = hold[i] if hold is not None else 0
        for i, msg in enumerate(self._rpdo):
            st.pack_into(msg.data, 0, cw[i], target[i])
            self._tx(msg)

    def shutdown(self) -> None:
        """Drives still enabled (the cycle did not stop them): a CiA-402 quick stop, its ramp
        (0x605A quick stop ramp, the drive's quick-stop torque) followed cycle by cycle for at
        most SHUTDOWN_RAMP_S; then zero torque, disable voltage (drives to SWITCH ON DISABLED,
        their holding brakes engaged), one cycle, then NMT pre-operational."""
        if self._phase == _OFF and not self._tpdo1:
            return
        if self._phase in (_ENABLING, _ENABLED, _STOPPING):
            self.quick_stop()
            period = self.config.cycle
            pace = 0.8 * period  # a little early: the drives' SYNC watchdog keeps its margin
            t_next = time.monotonic()
            for _ in range(math.ceil(SHUTDOWN_RAMP_S / pace)):
                if self._phase != _STOPPING:
                    break
                self._send_rpdos()
                self.sync()
                if self._pump is None:  # the drives' SYNC rate (their SYNC watchdog)
                    t_next += pace
                    time.sleep(max(0.0, t_next - time.monotonic()))
        for i in range(len(self._cw)):
            self._cw[i] = _CW_DISABLE
        self._phase = _DISABLED
        self._send_rpdos()
        self.sync()
        self._phase = _OFF
        self._send(NMT, bytes((NmtCommand.PRE_OPERATIONAL, 0)))
        self._drain()
