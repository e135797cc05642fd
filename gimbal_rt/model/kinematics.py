"""Forward kinematics of the gimbal and its world frame (thesis Eq 2.1-2.3, Tables 2.1 and 4.1).

Owns the frames: DH frames 0..3 (all origins at the axes' intersection, z0 pointing down along
gravity) and the world base frame of Table 4.1 (z up). The camera's optical axis is z3, the axis
of joint 3 (the roll axis: tilt = -q3, Eq 4.5). Must not know about dynamics.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gimbal_rt.model import _generated as gen

__all__ = ["dh_rotation", "forward_kinematics", "optical_axis", "optical_axis_frame0",
           "R_WORLD_0", "link_rotations"]

FloatArray = NDArray[np.float64]


def dh_rotation(theta: float, alpha: float) -> FloatArray:
    """Rotation block of the DH homogeneous transform A_{i-1}^i (Eq 2.1)."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]])


# Table 2.1: theta offsets and alpha per link (a_i = d_i = 0).
DH_THETA_OFFSET = (math.pi / 2, -math.pi / 2, 0.0)
DH_ALPHA = (math.pi / 2, -math.pi / 2, 0.0)

#: Frame 0 expressed in the world base frame (Table 4.1: theta = pi/2, alpha = pi). Rounded to
#: exact integers: the transform is a signed permutation, and float noise of cos(pi/2) would
#: only blur the pointing checks.
R_WORLD_0: FloatArray = np.round(dh_rotation(math.pi / 2, math.pi))
R_WORLD_0.setflags(write=False)


def link_rotations(q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """R_0^1, R_0^2, R_0^3 by chaining the DH rotations of Table 2.1 (Eq 2.2), numerically."""
    qa = np.asarray(q, dtype=float)
    r = np.eye(3)
    out = []
    for i in range(3):
        r = r @ dh_rotation(float(qa[i]) + DH_THETA_OFFSET[i], DH_ALPHA[i])
        out.append(r)
    return out[0], out[1], out[2]


def forward_kinematics(q: ArrayLike) -> FloatArray:
    """Rotation of frame 3 in frame 0, T_0^3 of Eq 2.3 (from the generated derivation)."""
    qa = np.asarray(q, dtype=float)
    return np.array(gen.rotation03(float(qa[0]), float(qa[1]), float(qa[2]))).reshape(3, 3)


def optical_axis(q: ArrayLike) -> FloatArray:
    """Unit vector of the camera's optical axis (z3) in the world frame of Table 4.1."""
    return R_WORLD_0 @ forward_kinematics(q)[:, 2]


def optical_axis_frame0(q1: float, q2: float, q3: float) -> tuple[float, float, float]:
    """The optical axis z3 in frame 0 from floats, allocation-free (third column of Eq 2.3).

    For per-cycle use (pointing metrics): angles between two axes are the same in frame 0 and
    in the world frame, and this skips building arrays.
    """
    r = gen.rotation03(q1, q2, q3)
    return r[2], r[5], r[8]
