"""Pointing IK (thesis Eq 4.1-4.5) against the model's forward kinematics in the world frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gimbal_rt.model import forward_kinematics, optical_axis
from gimbal_rt.planner import azimuth_elevation, nearest_wrap, pointing_ik

coord = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
angle = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)


def _angle_between(u: np.ndarray, v: np.ndarray) -> float:
    # atan2 of |u x v| and u.v: accurate near 0, unlike acos of the cosine.
    return math.atan2(float(np.linalg.norm(np.cross(u, v))), float(np.dot(u, v)))


@given(x=coord, y=coord, z=coord, tilt=st.floats(-1.5, 1.5), cur=angle)
def test_optical_axis_points_at_target(x: float, y: float, z: float, tilt: float,
                                       cur: float) -> None:
    p = np.array([x, y, z])
    if np.linalg.norm(p) < 1e-3:
        return
    q = pointing_ik((x, y, z), tilt, cur)
    assert _angle_between(optical_axis(q), p) < 1e-9
    assert q[2] == -tilt
    assert -math.pi / 2 <= q[1] <= math.pi / 2
    assert -2 * math.pi <= q[0] <= 2 * math.pi


@given(x=coord, y=coord, z=coord, cur=angle)
def test_q1_is_the_wrap_nearest_the_current_angle(x: float, y: float, z: float,
                                                   cur: float) -> None:
    if math.hypot(x, y) < 1e-3:
        return
    q1 = pointing_ik((x, y, z), 0.0, cur)[0]
    az, _ = azimuth_elevation(x, y, z)
    assert az is not None
    # q1 is -azimuth modulo 2 pi ...
    assert abs(math.remainder(q1 + az, 2 * math.pi)) < 1e-9
    # ... and no other wrap inside the range is nearer the current angle.
    for n in (-2, -1, 1, 2):
        other = q1 + 2 * math.pi * n
        if -2 * math.pi <= other <= 2 * math.pi:
            assert abs(other - cur) >= abs(q1 - cur) - 1e-9


def test_thesis_table_4_2_joint_angles() -> None:
    """Eq 4.3-4.4 on the Table 4.2 points, starting from q = 0 and chaining the nearest wrap."""
    pts = [(1, 0, 0), (1, 1, 0), (0, 1, 1), (1, 1, 1), (-1, -1, 1)]
    q1 = 0.0
    got = []
    for p in pts:
        q = pointing_ik(p, 0.0, q1)
        q1 = q[0]
        got.append(q[:2])
    pi = math.pi
    el = math.atan(1 / math.sqrt(2))
    want = [(0, 0), (-pi / 4, 0), (-pi / 2, -pi / 4), (-pi / 4, -el), (3 * pi / 4, -el)]
    np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-12)


def test_wrap_across_pi_takes_the_short_way() -> None:
    # Current q1 = 3.0 rad (just under pi); a target at azimuth +3.0 rad (q1 = -3.0 principal)
    # is reached by going on to 2 pi - 3.0 = 3.28 rad, not back by 6 rad.
    az = 3.0
    q1 = pointing_ik((math.cos(az), math.sin(az), 0.0), 0.0, 3.0)[0]
    assert q1 == pytest.approx(2 * math.pi - 3.0)
    # With a joint range of [-pi, pi] that wrap is not allowed: the principal value is used.
    q1 = pointing_ik((math.cos(az), math.sin(az), 0.0), 0.0, 3.0, (-math.pi, math.pi))[0]
    assert q1 == pytest.approx(-3.0)


def test_tie_goes_to_the_smaller_magnitude() -> None:
    assert nearest_wrap(3 * math.pi / 4, -math.pi / 4, -2 * math.pi, 2 * math.pi) == \
        pytest.approx(3 * math.pi / 4)


@pytest.mark.parametrize("z", [1.0, -2.5])
def test_vertical_target_keeps_q1(z: float) -> None:
    q = pointing_ik((0.0, 0.0, z), 0.3, 1.234)
    assert q[0] == 1.234
    assert q[1] == pytest.approx(-math.copysign(math.pi / 2, z))
    assert _angle_between(optical_axis(q), np.array([0.0, 0.0, z])) < 1e-12


def test_origin_is_refused() -> None:
    with pytest.raises(ValueError, match="origin"):
        pointing_ik((0.0, 0.0, 0.0), 0.0, 0.0)


def test_narrow_range_without_any_wrap_is_refused() -> None:
    with pytest.raises(ValueError, match="joint range"):
        pointing_ik((-1.0, 0.0, 0.0), 0.0, 0.0, (-1.0, 1.0))


def test_world_frame_is_z_up_table_4_1() -> None:
    # q = 0 looks along world +x; q2 = -pi/2 looks straight up (world +z): Table 4.1 frame.
    np.testing.assert_allclose(optical_axis([0.0, 0.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(optical_axis([0.0, -math.pi / 2, 0.0]), [0.0, 0.0, 1.0],
                               atol=1e-15)
    # Tilt rotates the image about the optical axis only: the axis stays put.
    r = forward_kinematics([0.4, -0.3, 0.0])
    r_t = forward_kinematics([0.4, -0.3, 0.7])
    np.testing.assert_allclose(r[:, 2], r_t[:, 2], atol=1e-15)
