"""Three emulated drives on one python-can bus, with one gimbal behind them.

Owns :class:`DriveEmulator`: the nodes (ids 1-3 = axes), the one physics state
(``gimbal_rt.model.Plant``, the coupled full model) and the sensors
(``drive_emulator.sensors.GimbalSensors``), the dispatch of received frames to the nodes, and
the ways to run: :meth:`DriveEmulator.process` / :meth:`DriveEmulator.poll` (lockstep: handle
what is on the bus now, deterministic, no sleeps, for a test or ``gimbal-rt sim`` running master
and drives in one thread) and :meth:`DriveEmulator.serve` (a loop on its own, real time).

Lockstep: no SYNC, no time passes. At each SYNC the sensors are latched from the state at that
instant, every node applies the targets it received since the previous SYNC, answers with its
TPDOs and returns its torque, and the plant is integrated one period with those torques held.
Nothing here reads a clock except :meth:`serve`, which passes its readings to ``tick``.
Robustness: whatever arrives (wrong lengths, unknown ids, garbage), a frame gets an SDO abort
or nothing; no exception leaves :meth:`process` (an internal error is counted and logged).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import can

from drive_emulator.cascade import factory_gains
from drive_emulator.drive import DriveNode
from drive_emulator.sensors import GimbalSensors, SensorConfig, SensorFault
from gimbal_rt.model import GimbalParams, Plant
from gimbal_rt.model.integrator import MAX_STEP
from protocol.cia301 import HEARTBEAT, NMT, SDO_RX, SYNC, Emcy, ErrorRegister, NmtState
from protocol.datatypes import Value
from protocol.eds import load_dictionary
from protocol.scaling import Scaling

__all__ = ["EmulatorConfig", "DriveEmulator"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulated gimbal starts and what its sensors are like."""

    nodes: tuple[int, ...] = (1, 2, 3)
    period: float = 1e-3  # s of simulated time per SYNC
    q0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    qd0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    sensors: SensorConfig | None = None  # None: the defaults, with dt = period
    faults: tuple[SensorFault, ...] = ()
    params: GimbalParams | None = None
    substeps: int | None = None  # RK4 steps per SYNC period (None: the plant's own choice)

    def __post_init__(self) -> None:
        if not self.nodes or len(set(self.nodes)) != len(self.nodes) or not all(
                isinstance(n, int) and n in (1, 2, 3) for n in self.nodes):
            raise ValueError(f"nodes must be distinct axis numbers 1, 2, 3, got {self.nodes!r}")
        if not (isinstance(self.period, int | float) and math.isfinite(self.period)
                and 1e-4 <= self.period <= 0.1):
            raise ValueError(f"period must be in [0.0001, 0.1] s, got {self.period!r}")
        if round(self.period * 1e6) != self.period * 1e6:
            raise ValueError(f"period must be a whole number of microseconds, got {self.period}")
        for name in ("q0", "qd0"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
        if self.sensors is not None and abs(self.sensors.dt - self.period) > 1e-12:
            raise ValueError(f"sensors.dt ({self.sensors.dt}) must equal the period "
                             f"({self.period})")

    @property
    def sensor_config(self) -> SensorConfig:
        return self.sensors if self.sensors is not None else SensorConfig(dt=self.period)


class DriveEmulator:
    """The drives of ``config.nodes`` on ``bus`` (booted at construction: boot-up messages)."""

    def __init__(self, bus: can.BusABC, config: EmulatorConfig | None = None,
                 boot: bool = True) -> None:
        cfg = config if config is not None else EmulatorConfig()
        self.config = cfg
        self.bus = bus
        self.period = float(cfg.period)
        self.plant = Plant(cfg.params, cfg.q0, cfg.qd0, dt=self.period, substeps=cfg.substeps)
        self.sensors = GimbalSensors(cfg.sensor_config, seed=cfg.seed, faults=cfg.faults,
                                     q0=cfg.q0, qd0=cfg.qd0)
        self._scenario_faults = tuple(cfg.faults)
        self._runtime_faults: dict[tuple[int, str], SensorFault] = {}
        self.internal_errors = 0
        self.tx_errors = 0
        self.frames_in = 0
        self.frames_out = 0
        self.tx_hooks: list[Callable[[can.Message], None]] = []
        self._tau = [0.0, 0.0, 0.0]
        #: Simulated time (s) of the SYNCs processed, never reset (the lockstep clock of tick).
        self.sim_time = 0.0
        #: True state (q1, q2, q3, qd1, qd2, qd3) at the last SYNC, when the sensors latched it.
        self.latched: tuple[float, ...] = self.plant.state
        self._dispatch: dict[int, Callable[[bytes | bytearray], None]] = {}
        self.nodes: dict[int, DriveNode] = {}
        # The scaling objects describe the emulated hardware, so they follow the sensor model
        # (absolute encoder counts per axis turn, motor encoder lines x quadrature, gear).
        sc = cfg.sensor_config
        counts, gear = sc.position_counts_per_rev, sc.gear_ratio
        motor = sc.motor_lines_per_rev * sc.quadrature
        for node_id in cfg.nodes:
            d = load_dictionary(node_id)
            factory: dict[tuple[int, int], Value] = {
                (0x608F, 1): counts, (0x608F, 2): gear, (0x6090, 1): motor, (0x6090, 2): 1,
                (0x6091, 1): gear, (0x6091, 2): 1}
            scaling = Scaling.from_objects(int(d.default(0x6076, 0)), (counts, gear), (motor, 1),
                                           (gear, 1))
            self.nodes[node_id] = DriveNode(node_id, self, scaling=scaling,
                                            gains=factory_gains(node_id), factory=factory,
                                            dictionary=d)
        self._order = tuple(self.nodes[n] for n in sorted(self.nodes))
        self._rebuild_dispatch()
        if boot:
            self.boot()

    # ------------------------------------------------------------------ Host interface
    @property
    def k(self) -> int:
        """SYNCs processed so far = plant steps taken."""
        return self.plant.k

    def send(self, msg: can.Message) -> None:
        self.frames_out += 1
        for hook in self.tx_hooks:
            hook(msg)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            log.warning("drive emulator: send of 0x%03X failed: %s", msg.arbitration_id, exc)

    def restart_physics(self) -> None:
        """The gimbal back at the configured initial state, at time zero (k = 0).

        A simulation holds the gimbal while the master brings the drives up (as a holding brake
        would), so that scenario time 0 is the first cycle under control, whatever the length
        of the start-up walk. The fault schedule and the seeded noise follow k again from 0.
        """
        cfg = self.config
        self.plant.reset(cfg.q0, cfg.qd0)
        self.sensors.reset(cfg.q0, cfg.qd0)
        self.latched = self.plant.state
        for i in range(3):
            self._tau[i] = 0.0
        for node in self._order:  # CSP: the cascades start bumpless from the restarted pose
            node.cascade.reset()
            node.v[node.S_TP] = node.scaling.position_from_si(cfg.q0[node.axis - 1])

    def cob_ids_changed(self) -> None:
        self._rebuild_dispatch()

    def set_period(self, period: float) -> None:
        """The master's cycle period (written to a node's 0x1006): the one physics period.

        The gimbal is one body, so the last period written to any node holds for all three;
        the plant, the sensors' velocity differencing, the cascades and the PDO timers follow.
        Fault times of the scenario keep counting SYNCs at the new period.
        """
        if period == self.period:
            return
        self.period = float(period)
        cfg = self.config
        self.plant.dt = self.period
        self.plant.substeps = (cfg.substeps if cfg.substeps is not None
                               else max(1, math.ceil(self.period / MAX_STEP - 1e-9)))
        self.sensors.set_dt(self.period)
        for node in self._order:
            node.period_changed()

    def lockstep_tick(self) -> None:
        """``tick`` at the simulated time: heartbeats and watchdogs on the SYNC clock (lockstep
        in one process, where no wall clock may enter)."""
        self.tick(self.sim_time)

    def set_sensor_fault(self, axis: int, sensor: str, gain: float, offset: float,
                         drift: float) -> None:
        """A run-time partial fault of one sensor from the current SYNC on (healthy: removed)."""
        key = (axis, sensor)
        if gain == 1.0 and offset == 0.0 and drift == 0.0:
            if self._runtime_faults.pop(key, None) is None:
                return
        else:
            self._runtime_faults[key] = SensorFault(axis, sensor, start=self.k * self.period,
                                                    end=math.inf, gain=gain, offset=offset,
                                                    drift=drift)
        self.sensors.set_faults((*self._scenario_faults, *self._runtime_faults.values()))

    # ------------------------------------------------------------------ set-up
    def boot(self) -> None:
        """Power-on of every node: boot-up messages, PRE-OPERATIONAL."""
        for node in self._order:
            node.boot()

    def _rebuild_dispatch(self) -> None:
        """COB-ID -> handler, rebuilt only when a COB-ID changes (never per frame)."""
        if not hasattr(self, "_order"):
            return
        table: dict[int, list[Callable[[bytes | bytearray], None]]] = {}

        def add(cob: int, fn: Callable[[bytes | bytearray], None]) -> None:
            table.setdefault(cob, []).append(fn)

        add(NMT, self._on_nmt)
        add(SYNC, self._on_sync)
        for node in self._order:
            add(SDO_RX + node.id, node.on_sdo)
            for p in node.rpdos:
                if p.valid:
                    add(p.cob_id, _bind_rpdo(node, p))
            producer = node.heartbeat_producer
            if producer is not None:
                add(HEARTBEAT + producer, _bind_heartbeat(node))
        dispatch: dict[int, Callable[[bytes | bytearray], None]] = {}
        for cob, fns in table.items():
            dispatch[cob] = fns[0] if len(fns) == 1 else _fan_out(tuple(fns))
        self._dispatch = dispatch

    # ------------------------------------------------------------------ frames
    def process(self, msg: can.Message) -> None:
        """Handle one received frame. Never raises."""
        self.frames_in += 1
        try:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
                return
            handler = self._dispatch.get(msg.arbitration_id)
            if handler is not None:
                handler(msg.data)
        except Exception:  # a bug must not take the drives off the bus; it is counted
            self.internal_errors += 1
            log.exception("drive emulator: internal error on frame %s", msg)

    def poll(self, limit: int | None = None) -> int:
        """Process every frame pending on the bus now (at most ``limit``); returns the count."""
        n = 0
        recv = self.bus.recv
        process = self.process
        while limit is None or n < limit:
            msg = recv(0.0)
            if msg is None:
                break
            process(msg)
            n += 1
        return n

    def tick(self, now: float) -> None:
        """Time-based services of every node at time ``now`` (heartbeats, watchdogs)."""
        for node in self._order:
            try:
                node.tick(now)
            except Exception:
                self.internal_errors += 1
                log.exception("drive emulator: internal error in tick of node %d", node.id)

    def serve(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic,
              idle: float = 1e-3) -> None:
        """Run on the bus until ``stop`` is set: frames as they come, ``tick`` in between."""
        recv = self.bus.recv
        process = self.process
        tick = self.tick
        while not stop.is_set():
            try:
                msg = recv(idle)
            except (can.CanError, OSError) as exc:
                log.error("drive emulator: receive failed: %s", exc)
                time.sleep(idle)
                continue
            if msg is not None:
                process(msg)
            tick(clock())

    # ------------------------------------------------------------------ services
    def _on_nmt(self, data: bytes | bytearray) -> None:
        if len(data) != 2:
            return
        command, target = data[0], data[1]
        for node in self._order:
            if target in (0, node.id):
                node.on_nmt(command)

    def _on_sync(self, data: bytes | bytearray) -> None:
        if len(data) > 1:
            # a SYNC carries at most its counter byte (CiA 301, 0x1019); longer is not a SYNC
            for node in self._order:
                node._emcy(Emcy.SYNC_LENGTH, int(node.v[node.S_ERRREG]) | ErrorRegister.GENERIC
                           | ErrorRegister.COMMUNICATION)
            return
        plant = self.plant
        sensors = self.sensors
        s = plant.state
        self.latched = s
        sensors.sample(s[:3], s[3:], plant.k)
        pc, qm, qdm = sensors.position_counts, sensors.q_meas, sensors.qd_meas
        tau = self._tau
        # the counter whatever 0x1019 says (0: a SYNC without one): the master judges it
        counter = data[0] if data else 0
        for node in self._order:
            i = node.axis - 1
            node.v[node.S_TRUE_Q] = s[i]  # 0x2041, the simulation's truth (TPDO3 if mapped)
            tau[i] = node.on_sync(pc[i], qm[i], qdm[i], counter)
        plant.step(tau)
        self.sim_time += self.period

    # ------------------------------------------------------------------ diagnostics
    def nmt_states(self) -> dict[int, NmtState]:
        return {n.id: n.nmt for n in self._order}

    @property
    def torques(self) -> Sequence[float]:
        """The torques (N m) applied over the current period."""
        return tuple(self._tau)


def _bind_rpdo(node: DriveNode, pdo: object) -> Callable[[bytes | bytearray], None]:
    def handler(data: bytes | bytearray) -> None:
        node.on_rpdo(pdo, data)  # type: ignore[arg-type]
    return handler


def _bind_heartbeat(node: DriveNode) -> Callable[[bytes | bytearray], None]:
    def handler(data: bytes | bytearray) -> None:
        node.on_heartbeat_seen()
    return handler


def _fan_out(fns: Iterable[Callable[[bytes | bytearray], None]]
             ) -> Callable[[bytes | bytearray], None]:
    fns = tuple(fns)

    def handler(data: bytes | bytearray) -> None:
        for fn in fns:
            fn(data)
    return handler

