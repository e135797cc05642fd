"""The simulated hardware under the cycle: busless model, or emulated drives on a virtual bus.

Owns the two :class:`gimbal_rt.hardware.Hardware` implementations a simulation can run on:

- :class:`ModelHardware` (``--bus none``): the full plant and the sensor model, no fieldbus;
- :func:`embedded_hardware` (``--bus embedded``, the default) and the ``-i/-c`` variant: the
  three emulated CiA-402 drives (drive_emulator) on a python-can bus, driven by the service's
  own master (gimbal_rt.fieldbus) exactly as real drives would be, in lockstep.

drive_emulator is imported in gimbal_rt only by gimbal_rt/sim/* (this module, scenario, runner,
summary), and drive_emulator's own CLI imports gimbal_rt.sim.scenario (docs/design.md
layering). Both give the same timing: ``read(k)`` latches the state at t_k; the torque written
in cycle k acts over [t_{k+1}, t_{k+2}]. The bus adds only what a bus adds: per-mille torque
quantisation and the count <-> SI scaling read from the drives' dictionaries.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import can
import numpy as np
from numpy.typing import NDArray

from drive_emulator.cascade import PidCascade, factory_gains
from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.sensors import GimbalSensors
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig, MasterError
from gimbal_rt.hardware import Cause, NoBus
from gimbal_rt.model import GimbalParams, Plant
from gimbal_rt.sim.scenario import DT, Scenario
from protocol.bus import BusConfig, open_bus
from protocol.cia301 import Abort
from protocol.cia402 import Mode
from protocol.eds import load_dictionary
from protocol.scaling import Scaling

__all__ = ["ModelHardware", "EmbeddedHardware", "embedded_hardware", "external_hardware",
           "SIM_RESTART"]

#: The emulated drives' "simulation restart" object (docs/fieldbus.md): the gimbal back at its
#: initial state at SYNC 0, written once the drives are enabled (scenario time 0).
SIM_RESTART = (0x2040, 0)

_channels = itertools.count()


class _Cascades:
    """The drives' CSP side without a bus, as drive_emulator.drive does it per SYNC: the target
    latched from the last RPDO (position counts of the drive's scaling, from the EDS), each
    axis' PidCascade with the factory gains (0x2010 defaults), clipped to the drive's torque
    limit (0x6072 per mille of 0x6076)."""

    def __init__(self, q0: Sequence[float]) -> None:
        self.axes = []
        self.rad_per_count = []
        self.limit = []
        for axis in (1, 2, 3):
            d = load_dictionary(axis)
            sc = Scaling.from_dictionary(d)
            maxt = int(d.default(0x6072, 0))
            self.axes.append(PidCascade(factory_gains(axis), DT))
            self.rad_per_count.append(sc.rad_per_count)
            # the drive's own expression (drive_emulator.drive: permille * rated / 1e6)
            self.limit.append((maxt if maxt < 1000 else 1000) * sc.rated_torque_mnm / 1e6)
        self.target = [0.0, 0.0, 0.0]
        self.latch(q0)

    def latch(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        """The targets of the next SYNC, as the drive holds them: whole counts."""
        t = self.target
        for i in range(3):
            x = float(q_ref[i])
            if x == x:  # a non-finite target holds the last one (the master sends no NaN)
                t[i] = round(x / self.rad_per_count[i]) * self.rad_per_count[i]

    def reset(self) -> None:
        for ax in self.axes:
            ax.reset()


class ModelHardware(NoBus):
    """Plant + sensors with the fieldbus' one-cycle torque delay, and no bus.

    The health part of :class:`gimbal_rt.hardware.Hardware` is trivial: always healthy, every
    measurement fresh; ``quick_stop`` disables (zero torque from then on, as a disabled drive
    without a brake), ``enable`` enables again at once.

    ``position_mode`` (mode "drive-pid"): the drives' own CSP cascades, the same code the
    emulated drives run (drive_emulator.cascade), close the loop: ``write_positions(q_ref_k)``
    runs each axis' cascade on the sensors of SYNC k towards the target latched in the
    previous cycle, applies that torque over [t_k, t_{k+1}] (``tau_actual``), then latches
    q_ref_k quantised to the encoder counts, as a drive takes the RPDO's target at SYNC k+1.
    """

    def __init__(self, scenario: Scenario, params: GimbalParams,
                 position_mode: bool = False) -> None:
        sc = scenario
        self.plant = Plant(params, sc.q0, sc.qd0, dt=DT)
        self.sensors = GimbalSensors(sc.sensors, sc.seed, sc.faults, sc.q0, sc.qd0)
        self.q_meas = self.sensors.q_meas
        self.qd_meas = self.sensors.qd_meas
        self.q_clean = self.sensors.q_clean
        self.qd_clean = self.sensors.qd_clean
        self._latched = self.plant.state
        self._pending = [0.0, 0.0, 0.0]
        self.torque_quantum: tuple[float, ...] | None = None  # no bus: torques are exact
        self.fresh = [True, True, True]
        self._enabled = True
        self.position_mode = position_mode
        self.tau_actual = [0.0, 0.0, 0.0]
        self._cascades = _Cascades(sc.q0) if position_mode else None

    @property
    def enabled(self) -> bool:
        return self._enabled

    def health(self) -> Cause | None:
        return None

    def quick_stop(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        if not self._enabled and self._cascades is not None:
            self._cascades.reset()  # a drive entering OPERATION ENABLED starts bumpless
            self._cascades.latch(self.q_meas)
        self._enabled = True

    def drive_states(self) -> tuple[str, ...]:
        state = "OPERATION ENABLED" if self._enabled else "SWITCH ON DISABLED"
        return (state, state, state)

    def read(self, k: int) -> None:
        s = self.plant.state
        self._latched = s
        self.sensors.sample(s, s, k)

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        # Over [t_k, t_{k+1}] the drives hold the torque of the previous cycle.
        pending = self._pending
        self.plant.step(pending)
        if not self._enabled:
            pending[0] = pending[1] = pending[2] = 0.0
            return
        pending[0] = float(tau[0])
        pending[1] = float(tau[1])
        pending[2] = float(tau[2])

    def write_positions(self, q_ref: Sequence[float] | NDArray[np.float64]) -> None:
        """CSP (``position_mode``): see the class docstring."""
        cas = self._cascades
        if cas is None:
            raise RuntimeError("write_positions: this ModelHardware takes torques "
                               "(position_mode False)")
        tau = self.tau_actual
        if self._enabled:
            qm, qdm, target, lim = self.q_meas, self.qd_meas, cas.target, cas.limit
            for i, ax in enumerate(cas.axes):
                tau[i] = ax.step(target[i], qm[i], qdm[i], lim[i])
            cas.latch(q_ref)
        else:
            tau[0] = tau[1] = tau[2] = 0.0
        self.plant.step(tau)

    def truth(self) -> tuple[float, ...] | None:
        return self._latched

    def close(self) -> None:
        pass

    # The rest of gimbal_rt.hardware.Hardware (idle, bus counts: NoBus's): no ramps.
    @property
    def enable_error(self) -> str | None:
        return None

    @property
    def disabled(self) -> bool:
        return not self._enabled


class EmbeddedHardware(FieldbusHardware):
    """The master on a bus shared with the emulated drives it pumps (lockstep, one thread)."""

    def __init__(self, master: Cia402Master, emulator: DriveEmulator,
                 buses: tuple[can.BusABC, ...]) -> None:
        super().__init__(master, truth=lambda: emulator.latched)
        self.emulator = emulator
        self.sensors = emulator.sensors
        self.q_clean = emulator.sensors.q_clean
        self.qd_clean = emulator.sensors.qd_clean
        self._buses = buses

    def truth(self) -> tuple[float, ...]:
        return self.emulator.latched

    def close(self) -> None:
        try:
            super().close()
        finally:
            for bus in self._buses:
                bus.shutdown()


def _bus_config(interface: str, channel: str | None, bitrate: int | None) -> BusConfig:
    return BusConfig(interface=interface, channel=channel,
                     bitrate=bitrate if bitrate is not None else BusConfig.bitrate)


def embedded_hardware(scenario: Scenario, params: GimbalParams, interface: str = "virtual",
                      channel: str | None = None, bitrate: int | None = None,
                      report: bool = False, position_mode: bool = False) -> EmbeddedHardware:
    """Emulated drives and the master on one python-can bus, brought up to OPERATION ENABLED.

    ``interface``/``channel``: where the frames go ("virtual" by default, a private channel per
    call; a real interface puts them on that bus, where other tools can watch them), opened by
    ``protocol.bus.open_bus`` like every bus of the project. ``position_mode``: the drives in
    CSP, taking ``write_positions`` (their own cascade closes the loop).
    """
    sc = scenario
    if channel is None and interface == "virtual":
        channel = f"gimbal-sim-{next(_channels)}"
    bus_cfg = _bus_config(interface, channel, bitrate)
    drive_bus = open_bus(bus_cfg)
    try:
        master_bus = open_bus(bus_cfg)
    except BaseException:
        drive_bus.shutdown()
        raise
    try:
        emulator = DriveEmulator(drive_bus, EmulatorConfig(
            period=DT, q0=sc.q0, qd0=sc.qd0, seed=sc.seed, sensors=sc.sensors,
            faults=tuple(sc.faults), params=params))

        def pump() -> None:
            # the drives run when the master waits; heartbeats on the SYNC clock
            emulator.poll()
            emulator.lockstep_tick()

        master = Cia402Master(
            MasterConfig(bus=bus_cfg, cycle=DT, mode=Mode.CSP if position_mode else Mode.CST),
            bus=master_bus, pump=pump, report=print if report else None)
        master.start()
        # Scenario time 0 is the first cycle under control: the walk to OPERATION ENABLED
        # took some SYNCs, during which the simulated gimbal is held (see restart_physics).
        emulator.restart_physics()
    except BaseException:
        drive_bus.shutdown()
        master_bus.shutdown()
        raise
    return EmbeddedHardware(master, emulator, (drive_bus, master_bus))


def external_hardware(scenario: Scenario, interface: str, channel: str | None = None,
                      bitrate: int | None = None, realtime: bool = False, report: bool = False,
                      position_mode: bool = False, timeout: float = 1.0) -> FieldbusHardware:
    """The master against drives already on the bus (a ``drive-emulator`` process or real
    drives), brought up to OPERATION ENABLED.

    Lockstep (``realtime`` False): the drives advance one period per SYNC and the master waits
    up to ``timeout`` for each cycle's TPDOs; the drives' SYNC watchdog (0x2031) is turned off,
    since a lockstep master promises no SYNC rate. ``realtime``: the TPDO1 wait is half a cycle
    and the watchdog stays on. Emulated drives are recognised by their simulation objects:
    their true position comes over TPDO3 (0x2041: ``truth()`` gives q, with qd NaN) and they
    are put back at the scenario's initial state at SYNC 0 once enabled (:data:`SIM_RESTART`),
    as the embedded simulation does, so the two give the same run. Real drives (which have
    neither object) give no truth and start where they are.
    """
    mode = Mode.CSP if position_mode else Mode.CST
    bus_cfg = _bus_config(interface, channel, bitrate)
    for truth in (True, False):
        cfg = MasterConfig(bus=bus_cfg, cycle=DT, mode=mode, sync_watchdog=realtime,
                           timeout=timeout, tpdo_timeout=None if realtime else timeout,
                           truth_pdo=truth)
        master = Cia402Master(cfg, report=print if report else None)
        try:
            master.start()
            if truth:
                master.sdo_write(cfg.nodes[0], *SIM_RESTART, 1, "restart")
        except MasterError as exc:
            master.shutdown()
            master.close()
            if truth and exc.abort in (Abort.NO_OBJECT, Abort.NO_SUBINDEX):
                continue  # real drives: no simulation objects
            raise
        except BaseException:
            master.shutdown()
            master.close()
            raise
        return _ExternalHardware(master, scenario if truth else None)
    raise AssertionError("unreachable")


class _ExternalHardware(FieldbusHardware):
    """Drives of another process; with emulated ones, the truth comes over their TPDO3."""

    def __init__(self, master: Cia402Master, scenario: Scenario | None) -> None:
        q = master.q_true
        nan = math.nan
        super().__init__(master, (lambda: (q[0], q[1], q[2], nan, nan, nan))
                         if scenario is not None else None)
        self.sensors: GimbalSensors | None = None
        if scenario is not None:
            # what the drive process was told of its sensors (same scenario): for the summary's
            # injected-fault figures only; the measurements come over the bus
            sc = scenario
            self.sensors = GimbalSensors(sc.sensors, sc.seed, sc.faults, sc.q0, sc.qd0)

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.master.close()
