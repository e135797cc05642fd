"""The cycle's spec of a service run, from the service's configuration.

Owns :func:`build_spec`: what ``gimbal-rt run`` hands its cycle, and what ``gimbal-rt replay``
rebuilds from a service log's metadata (gimbal_rt.log.replay), by the same function; and
:func:`load_model`, the one place the service decides the controller's model and gains
(``--params`` / ``--gains`` over ``[model]`` over the shipped ones). Must import
nothing of the running service (service.service, service.zenoh_io, service.cli: zenoh, the
bus, the watchdog): with gimbal_rt.service.config it is the layer of the service that sits
below gimbal_rt.log (docs/design.md "Architecture").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from gimbal_rt.control.controller import ControllerConfig
from gimbal_rt.control.ipd import IpdConfig
from gimbal_rt.cycle.spec import CycleSpec
from gimbal_rt.ftc.pipeline import FtcConfig
from gimbal_rt.model.params import GimbalParams
from gimbal_rt.service.config import ConfigError, ServiceConfig

__all__ = ["build_spec", "load_model", "ServiceModel"]


@dataclass(frozen=True)
class ServiceModel:
    """What the service's controller believes: the model, its gains, and the files they came
    from (None: the shipped ones)."""

    params: GimbalParams
    gains: Any
    params_path: str | None
    gains_path: str | None


def load_model(cfg: ServiceConfig, params_file: str | None = None,
               gains_file: str | None = None) -> ServiceModel:
    """The controller's model and gains: ``params_file`` / ``gains_file`` (the command line)
    over ``cfg.model`` over the shipped ones (the shipped gains only if computed for the
    model, else synthesised for it). ConfigError naming the file and the key if one is bad,
    or if the gains were computed for another model."""
    from gimbal_rt.model.params import default_params, load_params
    from gimbal_rt.synthesis.gains import default_gains, load_gains

    m = cfg.model
    ppath, pwhere = ((params_file, "--params") if params_file is not None
                     else (m.params, f"{cfg.source}: model.params"))
    gpath, gwhere = ((gains_file, "--gains") if gains_file is not None
                     else (m.gains, f"{cfg.source}: model.gains"))
    try:
        params = load_params(ppath) if ppath is not None else default_params()
    except ValueError as exc:
        raise ConfigError(f"{pwhere}: {exc}") from None
    try:
        gains = load_gains(gpath, params) if gpath is not None else default_gains(params)
    except ValueError as exc:
        raise ConfigError(f"{gwhere}: {exc}") from None
    return ServiceModel(params, gains, ppath, gpath)


def build_spec(cfg: ServiceConfig, gains: Any, params: GimbalParams) -> CycleSpec:
    """The cycle's controller side from the service configuration (q0 None: hold where it is),
    with the controller's model ``params`` and its ``gains``, both decided by the caller (the
    service from ``--params`` / ``[model]``, replay from the log's metadata)."""
    dt = cfg.fieldbus.period
    ctrl = ControllerConfig(mode=cfg.controller.mode,
                            ipd=IpdConfig(torque_limit=cfg.torque_limit, dt=dt),
                            ftc=FtcConfig(dt=dt, estimator=cfg.controller.ftc_estimator))
    planner = {"dt": dt, "sample_rate_hz": 1.0 / dt, **cfg.planner_table}
    return CycleSpec(gains=gains, controller=ctrl, mode=cfg.controller.mode,
                     feedforward=cfg.controller.feedforward, planner=planner, q0=None,
                     dt=dt, overrun_limit=cfg.health.overruns,
                     overrun_grace=cfg.health.startup_grace_s, params=params,
                     name=f"gimbal-rt run {cfg.id}",
                     meta={"service_id": cfg.id, "config": cfg.source,
                           "bus": asdict(cfg.bus)})
