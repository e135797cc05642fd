"""The simulated hardware under the cycle: busless model, or emulated drives on a virtual bus.

Owns the two :class:`gimbal_rt.hardware.Hardware` implementations a simulation can run on:

- :class:`ModelHardware` (``--bus none``): the full plant and the sensor model, no fieldbus;
- :func:`embedded_hardware` (``--bus embedded``, the default) and the ``-i/-c`` variant: the
  three emulated CiA-402 drives (drive_emulator) on a python-can bus, driven by the service's
  own master (gimbal_rt.fieldbus) exactly as real drives would be, in lockstep.

This is the one place in gimbal_rt that imports drive_emulator (DESIGN.md layering). Both give
the same timing: ``read(k)`` latches the state at t_k; the torque written in cycle k acts over
[t_{k+1}, t_{k+2}]. The bus adds only what a bus adds: per-mille torque quantisation and the
count <-> SI scaling read from the drives' dictionaries.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import can
import numpy as np
from numpy.typing import NDArray

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from drive_emulator.sensors import GimbalSensors
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig
from gimbal_rt.model import GimbalParams, Plant
from gimbal_rt.sim.scenario import DT, Scenario

__all__ = ["ModelHardware", "EmbeddedHardware", "embedded_hardware"]

_channels = itertools.count()


class ModelHardware:
    """Plant + sensors with the fieldbus' one-cycle torque delay, and no bus."""

    def __init__(self, scenario: Scenario, params: GimbalParams) -> None:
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

    def read(self, k: int) -> None:
        s = self.plant.state
        self._latched = s
        self.sensors.sample(s, s, k)

    def write(self, tau: Sequence[float] | NDArray[np.float64]) -> None:
        # Over [t_k, t_{k+1}] the drives hold the torque of the previous cycle.
        pending = self._pending
        self.plant.step(pending)
        pending[0] = float(tau[0])
        pending[1] = float(tau[1])
        pending[2] = float(tau[2])

    def truth(self) -> tuple[float, ...]:
        return self._latched

    def close(self) -> None:
        pass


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


def embedded_hardware(scenario: Scenario, params: GimbalParams, interface: str = "virtual",
                      channel: str | None = None, bitrate: int | None = None,
                      report: bool = False) -> EmbeddedHardware:
    """Emulated drives and the master on one python-can bus, brought up to OPERATION ENABLED.

    ``interface``/``channel``: where the frames go ("virtual" by default, a private channel per
    call; a real interface puts them on that bus, where other tools can watch them).
    """
    sc = scenario
    if channel is None:
        channel = f"gimbal-sim-{next(_channels)}"
    kwargs: dict[str, object] = {"interface": interface, "channel": channel}
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    if interface == "virtual":
        kwargs["receive_own_messages"] = False
    drive_bus = can.Bus(**kwargs)  # type: ignore[arg-type]
    master_bus = can.Bus(**kwargs)  # type: ignore[arg-type]
    try:
        emulator = DriveEmulator(drive_bus, EmulatorConfig(
            period=DT, q0=sc.q0, qd0=sc.qd0, seed=sc.seed, sensors=sc.sensors,
            faults=tuple(sc.faults), params=params))
        master = Cia402Master(MasterConfig(cycle=DT), bus=master_bus, pump=emulator.poll,
                              report=print if report else None)
        master.start()
        # Scenario time 0 is the first cycle under control: the walk to OPERATION ENABLED
        # took some SYNCs, during which the simulated gimbal is held (see restart_physics).
        emulator.restart_physics()
    except BaseException:
        drive_bus.shutdown()
        master_bus.shutdown()
        raise
    return EmbeddedHardware(master, emulator, (drive_bus, master_bus))
