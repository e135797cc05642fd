"""Where the camera points, computed here from the thesis' tables (not from gimbal_rt): the
independent kinematics the end-to-end tests check a measured pose against."""

from __future__ import annotations

import math


def _dh(theta: float, alpha: float) -> list[list[float]]:
    """Rotation block of the DH transform (thesis Eq 2.1), written out here."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return [[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]]


def _mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def optical_axis_world(q: list[float]) -> list[float]:
    """z3 in the world frame: Table 2.1 (theta offsets pi/2, -pi/2, 0; alpha pi/2, -pi/2, 0)
    chained (Eq 2.2), then the world base of Table 4.1 (theta pi/2, alpha pi)."""
    r = _dh(math.pi / 2, math.pi)
    for qi, off, alpha in zip(q, (math.pi / 2, -math.pi / 2, 0.0),
                              (math.pi / 2, -math.pi / 2, 0.0), strict=True):
        r = _mul(r, _dh(qi + off, alpha))
    return [r[0][2], r[1][2], r[2][2]]


def angle_deg(a: list[float], b: tuple[float, ...]) -> float:
    dot = sum(x * y for x, y in zip(a, b, strict=True))
    na = math.sqrt(sum(x * x for x in a))
    nb = math.sqrt(sum(x * x for x in b))
    return math.degrees(math.acos(max(-1.0, min(1.0, dot / (na * nb)))))


# ------------------------------------------------------------------ the driver (in the netns)
