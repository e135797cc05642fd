"""The 1 kHz control law: LPV I-PD per link (thesis 3.3) and the controller that wraps it with FTC.

``ipd`` holds the I-PD loops; ``controller`` combines them with gimbal_rt.ftc into the one object
the cycle calls: ``GimbalController.step(q_meas, qd_meas, q_ref) -> tau``.
"""

from gimbal_rt.control.controller import CONTROLLER_MODES, ControllerConfig, GimbalController
from gimbal_rt.control.ipd import FHA_MAX_TORQUE_NM, IpdConfig, LpvIpd

__all__ = ["CONTROLLER_MODES", "ControllerConfig", "FHA_MAX_TORQUE_NM", "GimbalController",
           "IpdConfig", "LpvIpd"]
