"""Sensor fault-tolerant control (thesis ch. 5): observers, fault estimation, virtual sensors.

``observer`` (Luenberger observers, exact discretisation), ``estimators`` (RLS with forgetting,
the Eq 5.5 pseudo-inverse and the model-free kinematic estimator), ``pipeline`` (the final
scheme of Fig 5.15 for the three axes).
Nothing here computes torques or touches a bus.
"""

from gimbal_rt.ftc.estimators import FaultPinv, FaultRls
from gimbal_rt.ftc.observer import (
    DisturbanceObserver,
    FullObserver,
    PositionObserver,
    discretize_observer,
)
from gimbal_rt.ftc.pipeline import FtcAxis, FtcConfig, FtcPipeline

__all__ = ["DisturbanceObserver", "FaultPinv", "FaultRls", "FtcAxis", "FtcConfig", "FtcPipeline",
           "FullObserver", "PositionObserver", "discretize_observer"]
