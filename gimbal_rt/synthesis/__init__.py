"""LMI synthesis of the LPV I-PD controllers and Luenberger observers (thesis 3.3, 5.2-5.3).

``gains`` (data classes and the gains file) is light and imported by the control loop;
``design`` (cvxpy + Clarabel) and ``verify`` are imported only when synthesising.
"""

from gimbal_rt.synthesis.gains import (
    ControllerGains,
    Gains,
    GainsError,
    ObserverGains,
    ObserverLink,
    default_gains,
    load_gains,
    save_gains,
)
from gimbal_rt.synthesis.spec import DesignSpec, LoopSpec, SpecError, default_spec, load_spec

__all__ = [
    "ControllerGains", "Gains", "GainsError", "ObserverGains", "ObserverLink", "default_gains",
    "load_gains", "save_gains", "DesignSpec", "LoopSpec", "SpecError", "default_spec", "load_spec",
]
