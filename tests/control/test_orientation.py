"""Grasp orientation: the normal of a tilted plane, the tangent of a known needle arc, tip placement."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.control.orientation import (
    approach_axis,
    grasp_tip_pose,
    needle_grasp_rotation,
    needle_plane_normal,
    needle_tangent,
    rotation_from_axes,
    surface_normal,
    tissue_grasp_rotation,
)

MM = 1e-3
UP = np.array([0.0, 0.0, 1.0])
DOWN_R = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # tip z down, x along +x


def _tilted_plane(normal: np.ndarray, n: int = 9, spacing: float = 2 * MM) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    g = (np.arange(n) - n // 2) * spacing
    return np.array([i * a + j * b for i in g for j in g]) + np.array([0.0, 0.0, 0.01])


def _arc(radius: float, deg: np.ndarray) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], axis=1)


def _assert_rotation(R: np.ndarray) -> None:
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("up_sign", [1.0, -1.0])
def test_tissue_normal_of_a_tilted_plane_points_toward_up(up_sign):
    n_true = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    cloud = _tilted_plane(n_true)
    n = surface_normal(cloud, cloud[40], up_dir=up_sign * UP, k=16)
    np.testing.assert_allclose(n, up_sign * n_true, atol=1e-12)


def test_tissue_rotation_without_tilt_approaches_against_the_normal_with_least_wrist_turn():
    n_true = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    cloud = _tilted_plane(n_true)
    R = tissue_grasp_rotation(cloud, cloud[40], up_dir=UP, R_current=DOWN_R, shaft_dir=None, tilt=0.0)
    _assert_rotation(R)
    np.testing.assert_allclose(R[:, 2], -n_true, atol=1e-12)
    # hinge = the current x (1, 0, 0) projected perpendicular to z
    x = np.array([1.0, 0, 0]) - n_true[0] * n_true
    np.testing.assert_allclose(R[:, 0], x / np.linalg.norm(x), atol=1e-12)


def test_approach_tilts_toward_the_shaft_by_the_documented_blend():
    shaft = np.array([0.6, 0.0, -0.8])
    z = approach_axis(UP, shaft, 0.35)
    expected = 0.65 * np.array([0, 0, -1.0]) + 0.35 * shaft
    np.testing.assert_allclose(z, expected / np.linalg.norm(expected), atol=1e-12)
    np.testing.assert_allclose(approach_axis(UP, shaft, 0.0), [0, 0, -1.0])
    np.testing.assert_allclose(approach_axis(UP, None, 0.7), [0, 0, -1.0])
    np.testing.assert_allclose(approach_axis(UP, np.array([0, 0, 1.0]), 0.5), [0, 0, -1.0])  # cancels: no tilt


def test_flat_tissue_matches_the_scripted_experts_grasp_pose():
    """Same conventions as flowkit.sim.tasks.base.grasp_pose: flat tissue, up = +z, same tilt and hinge."""
    from flowkit.sim.tasks.base import grasp_pose

    class _Arm:  # the two things grasp_pose reads
        class features:
            jaw_length_m = 0.01

        @staticmethod
        def remote_center_world():
            return np.array([0.05, -0.02, 0.12])

    cloud = _tilted_plane(UP)
    point = cloud[40]
    shaft = point - _Arm.remote_center_world()
    shaft /= np.linalg.norm(shaft)
    hinge = np.array([0.8, 0.6, 0.0])
    R_cur = rotation_from_axes(np.array([0, 0, -1.0]), hinge)
    R = tissue_grasp_rotation(cloud, point, up_dir=UP, R_current=R_cur, shaft_dir=shaft, tilt=0.35)
    T = grasp_tip_pose(point, R, jaw_length_m=0.01, standoff_m=0.004)
    np.testing.assert_allclose(T, grasp_pose(_Arm, point, hinge, tilt_toward_rcm=0.35, standoff_m=0.004), atol=1e-12)


def test_grasp_tip_pose_puts_the_jaw_midpoint_on_the_point():
    R = DOWN_R
    p = np.array([0.01, 0.02, 0.0])
    T = grasp_tip_pose(p, R, jaw_length_m=0.008)
    np.testing.assert_allclose(T[:3, 3] + 0.004 * T[:3, 2], p, atol=1e-15)
    T_pre = grasp_tip_pose(p, R, jaw_length_m=0.008, standoff_m=0.01)
    np.testing.assert_allclose(T_pre[:3, 3], p + [0, 0, 0.014], atol=1e-15)  # tip above, z points down


@pytest.mark.parametrize("phi_deg", [30.0, 90.0, 140.0])
def test_needle_tangent_of_a_known_arc(phi_deg):
    cloud = _arc(0.01, np.arange(0.0, 180.0, 2.0))
    point = _arc(0.01, np.array([phi_deg]))[0]
    t = needle_tangent(cloud, point, radius_m=0.003)
    phi = np.deg2rad(phi_deg)
    assert abs(t @ np.array([-np.sin(phi), np.cos(phi), 0.0])) > 0.9995


def test_needle_rotation_hinge_on_tangent_approach_from_above_sign_from_current_x():
    cloud = _arc(0.01, np.arange(0.0, 180.0, 2.0))
    point = _arc(0.01, np.array([90.0]))[0]  # tangent there is -x (or +x)
    R = needle_grasp_rotation(cloud, point, up_dir=UP, R_current=DOWN_R, shaft_dir=None, tilt=0.0, radius_m=0.003)
    _assert_rotation(R)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1.0], atol=1e-9)  # from above the needle's plane
    np.testing.assert_allclose(R[:, 0], [1.0, 0, 0], atol=1e-3)  # +x: agrees with the current hinge
    flipped = DOWN_R @ np.diag([-1.0, -1.0, 1.0])  # the arm's x along -x now
    R2 = needle_grasp_rotation(cloud, point, up_dir=UP, R_current=flipped, shaft_dir=None, tilt=0.0, radius_m=0.003)
    np.testing.assert_allclose(R2[:, 0], [-1.0, 0, 0], atol=1e-3)


def test_straight_needle_plane_falls_back_to_up():
    line = np.stack([np.linspace(-0.01, 0.01, 11), np.zeros(11), np.zeros(11)], axis=1)
    n = needle_plane_normal(line, np.array([1.0, 0, 0]), up_dir=np.array([0.3, 0.0, 1.0]))
    np.testing.assert_allclose(n, [0, 0, 1.0], atol=1e-12)  # up made perpendicular to the tangent


def test_rotation_from_axes_handles_hint_parallel_to_z():
    R = rotation_from_axes(np.array([0, 0, -1.0]), np.array([0, 0, 1.0]), DOWN_R)
    _assert_rotation(R)
    np.testing.assert_allclose(R[:, 0], [1.0, 0, 0], atol=1e-12)  # fell back to the current x
