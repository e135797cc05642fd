"""Pointing inverse kinematics (thesis Eq 4.1-4.5) in the world base frame of Table 4.1.

Owns the map from "look at point p with tilt" to joint angles, including the cases the thesis
leaves open: the azimuth wrap at +-pi (of all q1 = -azimuth + 2 pi n inside the joint range,
the one nearest the current q1), a target straight above or below (azimuth undefined: q1 stays
where it is) and a target at the origin (refused). Must not know about time, limits or goals.

Frames: the world frame has z up (Table 4.1). With the DH chain of Table 2.1 the optical axis
z3 in the world frame is (cos q1 cos q2, -sin q1 cos q2, -sin q2), so q1 = -azimuth and
q2 = -elevation point it along p (Eq 4.3, 4.4); the camera's image rotation is q3 = -tilt
(Eq 4.5). q2 always comes out in [-pi/2, pi/2]; the other solution (q1 + pi, pi - q2, with the
camera upside down) is never chosen.
"""

from __future__ import annotations

import math

__all__ = ["azimuth_elevation", "pointing_ik", "nearest_wrap", "VERTICAL_TOL"]

#: A target whose horizontal distance is below this fraction of its norm counts as vertical.
VERTICAL_TOL = 1e-9

TWO_PI = 2.0 * math.pi


def azimuth_elevation(x: float, y: float, z: float) -> tuple[float | None, float]:
    """(azimuth, elevation) of Eq 4.1-4.2; azimuth is None for a (near) vertical target.

    Raises ValueError for the origin, where neither is defined.
    """
    r_xy = math.hypot(x, y)
    norm = math.hypot(r_xy, z)
    if not norm > 0.0:
        raise ValueError("target is the origin: no direction to point at")
    elevation = math.atan2(z, r_xy)
    if r_xy <= VERTICAL_TOL * norm:
        return None, math.copysign(math.pi / 2, z)
    return math.atan2(y, x), elevation


def nearest_wrap(angle: float, current: float, lo: float, hi: float) -> float | None:
    """The angle + 2 pi n inside [lo, hi] nearest to ``current``; None if none is inside.

    Ties (a half turn either way) go to the candidate of smaller magnitude, so the choice is
    deterministic and equals the thesis' principal value when that is one of them.
    """
    n0 = round((current - angle) / TWO_PI)
    best: float | None = None
    best_key = (math.inf, math.inf)
    for n in (n0 - 1, n0, n0 + 1):
        cand = angle + n * TWO_PI
        if not lo <= cand <= hi:
            continue
        key = (round(abs(cand - current), 12), abs(cand))
        if key < best_key:
            best, best_key = cand, key
    if best is None:
        # The range is narrower than a turn and the nearest three candidates missed it:
        # fall back to any candidate inside (there is at most one per turn of range).
        n_lo = math.ceil((lo - angle) / TWO_PI)
        cand = angle + n_lo * TWO_PI
        if cand <= hi:
            best = cand
    return best


def pointing_ik(
    target: tuple[float, float, float],
    tilt: float,
    current_q1: float,
    q1_range: tuple[float, float] = (-TWO_PI, TWO_PI),
) -> tuple[float, float, float]:
    """Joint angles that point the optical axis at ``target`` with image rotation ``tilt``.

    q1 = -azimuth (Eq 4.3), chosen among its 2 pi wraps inside ``q1_range`` nearest to
    ``current_q1``; for a vertical target q1 = current_q1. q2 = -elevation (Eq 4.4),
    q3 = -tilt (Eq 4.5). Raises ValueError for the origin or when no wrap of q1 fits the range.
    """
    az, el = azimuth_elevation(*target)
    if az is None:
        q1 = current_q1
    else:
        found = nearest_wrap(-az, current_q1, q1_range[0], q1_range[1])
        if found is None:
            raise ValueError(
                f"azimuth {math.degrees(az):.2f} deg needs q1 = {-az:.4f} rad (+- 2 pi n), "
                f"none of which is inside the joint range [{q1_range[0]:.4f}, {q1_range[1]:.4f}]"
            )
        q1 = found
    return (q1, -el, -tilt)
