"""Pose config values and transform helpers."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.robots.transforms import Pose, as_pose_matrix, invert, pose_error, rot_z, trans


def test_pose_round_trip_and_validation():
    T = trans(0.1, -0.2, 0.3) @ rot_z(0.7)
    P = Pose.from_matrix(T)
    np.testing.assert_allclose(P.matrix(), T, atol=1e-12)
    with pytest.raises(ConfigError, match="unit quaternion"):
        Pose(quat_xyzw=(0.0, 0.0, 0.0, 2.0))
    with pytest.raises(ConfigError, match="position_m"):
        Pose(position_m=(0.0, float("nan"), 0.0))
    hash(P)  # configs must be hashable


def test_look_at_points_minus_z_at_target_and_y_up():
    T = Pose.look_at((0.0, -0.1, 0.2), (0.0, 0.0, 0.0)).matrix()
    d = -T[:3, 3] / np.linalg.norm(T[:3, 3])
    np.testing.assert_allclose(-T[:3, 2], d, atol=1e-12)
    assert T[2, 1] > 0  # +y leans up
    C = Pose.camera_look_at((0.0, -0.1, 0.2), (0.0, 0.0, 0.0)).matrix()
    np.testing.assert_allclose(C[:3, 2], d, atol=1e-12)  # OpenCV: z looks at the target
    assert C[2, 1] < 0  # y points down in the image
    with pytest.raises(ConfigError, match="parallel"):
        Pose.look_at((0, 0, 1), (0, 0, 0))


def test_invert_and_pose_error():
    T = trans(0.1, 0.2, 0.3) @ rot_z(0.5)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    pe, re = pose_error(T, T @ trans(0.003) @ rot_z(0.01))
    assert pe == pytest.approx(0.003) and re == pytest.approx(0.01)
    with pytest.raises(ValueError, match="proper rotation"):
        as_pose_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
