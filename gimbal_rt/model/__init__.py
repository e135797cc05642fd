"""The gimbal model: the one place the physics lives (thesis ch. 2 and 3.1-3.2).

Public API (docs/design.md "Model API"): ``forward_kinematics(q)``, ``mass_matrix(q)``,
``coriolis_matrix(q, qd)``, ``gravity_torque(q)``, each on numpy arrays in SI units, plus the
plant integrator and the control-oriented model. Everything else in the project (emulator
physics, synthesis, observers, planner feed-forward) takes its physics from here.
"""

from gimbal_rt.model.control import ControlModel, control_model
from gimbal_rt.model.dynamics import (
    coriolis_matrix,
    forward_dynamics,
    gravity_torque,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from gimbal_rt.model.integrator import Plant
from gimbal_rt.model.kinematics import R_WORLD_0, forward_kinematics, optical_axis
from gimbal_rt.model.params import (
    GimbalParams,
    LinkParams,
    ParamsError,
    default_params,
    load_params,
)

__all__ = [
    "ControlModel", "GimbalParams", "LinkParams", "ParamsError", "Plant", "R_WORLD_0",
    "control_model", "coriolis_matrix", "default_params", "forward_dynamics",
    "forward_kinematics", "gravity_torque", "kinetic_energy", "load_params", "mass_matrix",
    "optical_axis", "potential_energy",
]
