"""``gimbal-rt sim``'s wiring: a scenario onto the one control cycle (gimbal_rt.cycle).

Owns :func:`spec_from_scenario` (a Scenario as a :class:`gimbal_rt.cycle.CycleSpec`),
:func:`sim_hardware` (the hardware a simulation runs on, one entry for every bus: the busless
model, ``bus="none"``; the emulated drives behind the fieldbus master on a bus of this
process, ``"embedded"``; the master against drives already on a bus, ``"external"``; see
gimbal_rt.sim.hardware), :func:`run_scenario` (one run on any of them, what ``gimbal-rt sim``
and ``sim --out`` call) and :class:`SimRunner`: the clock (lockstep, or real time with
``--realtime``), the sinks (summary metrics, the optional full record, a per-row hook, any
extra sink such as the MCAP logger) and the summary around one :class:`gimbal_rt.cycle.Cycle`,
which holds all the per-cycle logic (the timing, docs/design.md "One cycle": at SYNC k the
sensors are latched from the plant state at t_k, the controller computes tau_k from them, and
tau_k acts over [t_{k+1}, t_{k+2}]). Scenario goals enter the cycle's inbox at their cycle, as
zenoh goals do in the service. Mode "drive-pid" runs on the hardware in position mode: the
drives' own CSP cascades (drive_emulator.cascade, over the bus or busless) close the loop.
The plant (``Scenario.plant``, from ``[plant] file`` or ``--plant``) is what the hardware
simulates; the controller's model is ``SimRunner(params=...)`` (``--params``; default: the
shipped parameters), decided once there with the gains and handed down; the summary records
both hashes (``model_hash``, ``plant_hash``).
Must not write files or log, and must not hold cycle logic.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from gimbal_rt.cycle import (
    CallbackSink,
    Cycle,
    CycleRecord,
    CycleSpec,
    LockstepClock,
    RealtimeClock,
    RecordSink,
    ScheduledGoal,
    SetpointStep,
    SineRef,
    Sink,
)
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.hardware import Hardware
from gimbal_rt.model import GimbalParams, Plant, default_params
from gimbal_rt.sim.hardware import ModelHardware, embedded_hardware, external_hardware
from gimbal_rt.sim.scenario import DT, Scenario
from gimbal_rt.sim.summary import Metrics, MetricsSink
from gimbal_rt.synthesis.gains import Gains, default_gains, load_gains

__all__ = ["SimRunner", "SimResult", "Hook", "BUSES", "run_scenario", "sim_hardware",
           "spec_from_scenario", "scenario_gains", "plant_params", "plant_hash"]

#: Called once per cycle with the row just recorded (values in record.COLUMNS order).
Hook = Callable[[tuple[float, ...]], None]

Bus = Literal["none", "embedded", "external"]
#: What ``bus`` may say (``True`` / ``False``: the old form, "embedded" / "none").
BUSES: tuple[str, ...] = ("none", "embedded", "external")


@dataclass
class SimResult:
    summary: dict[str, Any]
    record: CycleRecord | None
    estimates: list[dict[str, Any]] = field(default_factory=list)


def _load_dict(load: Any) -> dict[str, Any] | None:
    """The master's start-up bus-load figures (protocol.busload.BusLoad) for the summary."""
    if load is None:
        return None
    return {"bitrate": load.bitrate, "nominal_pct": 100 * load.nominal,
            "worst_pct": 100 * load.worst, "cyclic_nominal_pct": 100 * load.cyclic_nominal,
            "cyclic_worst_pct": 100 * load.cyclic_worst}


def scenario_gains(scenario: Scenario, params: GimbalParams) -> Gains:
    """The gains a scenario names (``[controller] gains``, ``Scenario.gains_file``), else the
    shipped ones, for the controller's model ``params``."""
    gp = scenario.gains_file
    return load_gains(gp, params) if gp is not None else default_gains(params)


def spec_from_scenario(scenario: Scenario, gains: Gains, params: GimbalParams) -> CycleSpec:
    """The cycle a scenario describes: its controller, start pose and scripted reference
    (setpoint steps, sines, goals at the cycle they are sent), run with ``gains`` on the
    controller's model ``params`` (both decided by the caller). A sim reports deadline misses
    but is not stopped by them (``overrun_limit`` None)."""
    sc = scenario
    return CycleSpec(
        gains=gains, controller=sc.controller, mode=sc.mode, feedforward=sc.feedforward,
        planner=dict(sc.planner) if sc.goals else None, q0=sc.q0, qd0=sc.qd0,
        setpoints=tuple(SetpointStep(round(s.at / DT), s.q) for s in sc.setpoints),
        sines=tuple(SineRef(s.axis, s.amplitude, 2.0 * math.pi / s.period, round(s.start / DT),
                            round(s.end / DT), s.phase) for s in sc.sines),
        goals=tuple(ScheduledGoal(round(g.at / DT), dict(g.fields)) for g in sc.goals),
        dt=DT, overrun_limit=None, params=params, name=sc.name,
        meta={"scenario": sc.source, "seed": sc.seed})


def plant_params(scenario: Scenario) -> GimbalParams:
    """What the simulated gimbal is: the scenario's plant (``[plant] file`` / ``--plant``),
    else the shipped parameters. Never the controller's model: a ``--params`` file changes
    what the controller believes, not the gimbal it drives."""
    return scenario.plant if scenario.plant is not None else default_params()


def plant_hash(scenario: Scenario, hardware: Hardware) -> str | None:
    """The identity hash of the plant ``hardware`` simulates: its own plant's (busless model,
    embedded drives); drives of another process: the scenario's plant, which they were told
    to run (``drive-emulator --scenario``), else None (unknown, e.g. real drives)."""
    plant = getattr(hardware, "plant", None)
    if plant is None:
        plant = getattr(getattr(hardware, "emulator", None), "plant", None)
    if isinstance(plant, Plant):
        return plant.params.hash
    return scenario.plant.hash if scenario.plant is not None else None


def bus_kind(bus: Bus | bool) -> str:
    """The ``--bus`` kind of ``bus`` (True: embedded, False: none); ValueError if unknown."""
    if bus is True:
        return "embedded"
    if bus is False:
        return "none"
    if bus not in BUSES:
        raise ValueError(f"--bus: expected one of {', '.join(BUSES)}, got {bus!r}")
    return bus


def sim_hardware(scenario: Scenario, bus: Bus | bool = "embedded", interface: str | None = None,
                 channel: str | None = None, bitrate: int | None = None,
                 report: bool = False, realtime: bool = False) -> Hardware:
    """The hardware ``scenario`` runs on, up and enabled (the caller closes it):

    - ``"none"``: the busless model (gimbal_rt.sim.hardware.ModelHardware);
    - ``"embedded"``: the emulated drives in this process and the master on one python-can bus
      (``interface`` default "virtual", a private channel);
    - ``"external"``: the master against drives already on ``interface``/``channel`` (a
      ``drive-emulator`` process or real drives), lockstep or ``realtime``.

    Mode "drive-pid": the drives in CSP (position targets, their own cascade); else CST.
    ``report``: print the master's start-up bus-load table. The simulated gimbal is
    :func:`plant_params` (the scenario's plant, else the shipped parameters); ``"external"``'s
    is the drives' own.
    """
    b = bus_kind(bus)
    plant = plant_params(scenario)
    position = scenario.mode == "drive-pid"
    if b == "none":
        if interface not in (None, "virtual") or channel is not None:
            raise ValueError("-i/-c: give either --bus none or a bus (-i/-c), not both")
        return ModelHardware(scenario, plant, position_mode=position)
    if b == "embedded":
        return embedded_hardware(scenario, plant, interface=interface or "virtual",
                                 channel=channel, bitrate=bitrate, report=report,
                                 position_mode=position)
    if interface is None:
        raise ValueError("--bus external: give the bus the drives are on (-i IFACE -c CHAN)")
    return external_hardware(scenario, interface, channel, bitrate, realtime=realtime,
                             report=report, position_mode=position)


class SimRunner:
    """One scenario on the cycle, lockstep (as fast as the CPU allows) or in real time."""

    def __init__(self, scenario: Scenario, gains: Gains | None = None, record: bool = True,
                 hook: Hook | None = None, realtime: bool = False,
                 hardware: Hardware | None = None, sinks: Iterable[Sink] = (),
                 params: GimbalParams | None = None) -> None:
        """``params``: the controller's model (feed-forward, gain schedule, FTC observers, the
        log's model hash; None: the shipped parameters); ``gains``: the controller's gains
        (None: the scenario's ``[controller] gains``, else the shipped gains, for ``params``).
        Both are decided here once and handed down; the plant is the scenario's
        (:func:`plant_params`), apart from the model.
        ``record``: keep every cycle's row (else only the running metrics, constant memory);
        ``hook``: called with each row; ``realtime``: pace cycles to the wall clock
        (gimbal_rt.cycle.RealtimeClock; a cycle that ends after the next deadline counts as a
        deadline miss); ``hardware``: what the cycle reads and writes (default: the busless
        model; see :func:`sim_hardware`); ``sinks``: more sinks for the cycle's rows and
        events (e.g. gimbal_rt.log's MCAP sink; their owner closes them)."""
        self.scenario = sc = scenario
        self.realtime = realtime
        self.params = params if params is not None else default_params()
        self.gains = gains if gains is not None else scenario_gains(sc, self.params)
        self.spec = spec_from_scenario(sc, self.gains, self.params)
        self.record = CycleRecord(sc.cycles) if record else None
        self.hook = hook
        self.extra_sinks = list(sinks)
        if hardware is None:
            hardware = ModelHardware(sc, plant_params(sc), position_mode=sc.mode == "drive-pid")
        self.hardware = hardware
        self.sensors = getattr(hardware, "sensors", None)
        self.clock = (RealtimeClock(DT, cpu_dma_latency_us=0) if realtime  # as the service
                      else LockstepClock())
        self.cycle = Cycle(self.spec, hardware, self.clock)
        self.controller = self.cycle.controller
        self.metrics = Metrics(sc)

    def run(self) -> SimResult:
        sc = self.scenario
        hw = self.hardware
        metrics = MetricsSink(self.metrics, background=self.realtime, record=self.record)
        sinks: list[Sink] = [metrics]
        if self.record is not None:
            sinks.append(RecordSink(self.record))
        if self.hook is not None:
            sinks.append(CallbackSink(self.hook))
        sinks.extend(self.extra_sinks)
        self.cycle.set_sinks(sinks)
        wall0 = time.perf_counter()
        try:
            self.cycle.run(sc.cycles)
        finally:
            wall = time.perf_counter() - wall0
            metrics.close()
        ftc = self.cycle.ftc
        estimates = ftc.estimates() if ftc is not None else []
        summary = self.metrics.summary(wall, metrics.goals, estimates, self.sensors)
        summary["bus"] = "fieldbus" if isinstance(hw, FieldbusHardware) else "none"
        if isinstance(hw, FieldbusHardware):
            summary["fieldbus"] = {"missed_tpdo": hw.missed,
                                   "bus_load": _load_dict(hw.master.load)}
        summary["model_hash"] = self.params.hash
        summary["plant_hash"] = plant_hash(sc, hw)
        summary["deadline_misses"] = self.cycle.timing.misses
        summary["realtime"] = self.realtime
        if self.realtime:
            summary["timing"] = self.cycle.timing.snapshot()
        return SimResult(summary, self.record, estimates)


def run_scenario(scenario: Scenario, bus: Bus | bool = "embedded", interface: str | None = None,
                 channel: str | None = None, bitrate: int | None = None, report: bool = False,
                 hardware: Hardware | None = None, realtime: bool = False,
                 **kwargs: Any) -> SimResult:
    """Run ``scenario`` once, on ``hardware`` if given (the caller's: not closed here), else on
    the hardware :func:`sim_hardware` opens for ``bus`` ("none", "embedded" (default),
    "external"; True / False: "embedded" / "none"), which is closed however the run ends.

    ``kwargs`` go to :class:`SimRunner` (``params``: the controller's model, ``gains``,
    ``record``, ``hook``, ``sinks``);
    ``report``: print the master's start-up bus-load table.
    """
    own = hardware is None
    hw = hardware if hardware is not None else sim_hardware(
        scenario, bus, interface, channel, bitrate, report=report, realtime=realtime)
    try:
        return SimRunner(scenario, hardware=hw, realtime=realtime, **kwargs).run()
    finally:
        if own:
            hw.close()
