"""The cycle's spec of a service run, from the service's configuration.

Owns :func:`build_spec`: what ``gimbal-rt run`` hands its cycle, and what ``gimbal-rt replay``
rebuilds from a service log's metadata (gimbal_rt.log.replay), by the same function. Must import
nothing of the running service (service.service, service.zenoh_io, service.cli: zenoh, the
bus, the watchdog): with gimbal_rt.service.config it is the layer of the service that sits
below gimbal_rt.log (docs/design.md "Architecture").
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from gimbal_rt.control.controller import ControllerConfig
from gimbal_rt.control.ipd import IpdConfig
from gimbal_rt.cycle.spec import CycleSpec
from gimbal_rt.ftc.pipeline import FtcConfig
from gimbal_rt.service.config import ServiceConfig

__all__ = ["build_spec"]


def build_spec(cfg: ServiceConfig, gains: Any) -> CycleSpec:
    """The cycle's controller side from the service configuration (q0 None: hold where it is)."""
    dt = cfg.fieldbus.period
    ctrl = ControllerConfig(mode=cfg.controller.mode,
                            ipd=IpdConfig(torque_limit=cfg.torque_limit, dt=dt),
                            ftc=FtcConfig(dt=dt))
    planner = {"dt": dt, "sample_rate_hz": 1.0 / dt, **cfg.planner_table}
    return CycleSpec(gains=gains, controller=ctrl, mode=cfg.controller.mode,
                     feedforward=cfg.controller.feedforward, planner=planner, q0=None,
                     dt=dt, overrun_limit=cfg.health.overruns, name=f"gimbal-rt run {cfg.id}",
                     meta={"service_id": cfg.id, "config": cfg.source,
                           "bus": asdict(cfg.bus)})
