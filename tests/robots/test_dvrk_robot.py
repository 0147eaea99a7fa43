"""The dVRK adapter through the Robot interface (no simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from robot_samplers import sample_psm_joints

from flowkit.errors import ConfigError
from flowkit.robots import Pose, UnreachableTargetError, get_robot
from flowkit.robots.dvrk import DvrkConfig, PsmConfig
from flowkit.robots.dvrk.kinematics_psm import dh_frames
from flowkit.robots.transforms import pose_error, trans


@pytest.fixture
def dvrk():
    return get_robot("dvrk")


def test_tip_pose_is_rcm_pose_times_dh_fk(dvrk):
    arm = dvrk.arm("psm1")
    arm.set_joint_positions(np.zeros(6))
    # q = 0: tip 6.5 mm in front of the RCM frame origin along +z_rcm (see test_psm_kinematics)
    T_w_rcm = arm.T_world_rcm
    np.testing.assert_allclose(arm.tip_pose()[:3, 3], T_w_rcm[:3, 3] + 0.0065 * T_w_rcm[:3, 2], atol=1e-12)


def test_move_to_round_trip_and_world_rcm(dvrk, rng):
    for name in dvrk.arm_names:
        arm = dvrk.arm(name)
        for q in sample_psm_joints(rng, 30):
            T = arm.forward_tip(q)
            arm.move_to(T)
            pe, re = pose_error(T, arm.tip_pose())
            assert pe < 1e-4 and math.degrees(re) < 0.1
            p, d = arm.shaft_axis_world()
            np.testing.assert_allclose(p, arm.remote_center_world())
            # the wrist-pitch point (DH frame 4, world) lies on that line, q3 - 0.0156 m from the RCM
            q3 = arm.joint_positions[2]
            w = (arm.T_world_rcm @ dh_frames(arm.joint_positions[:6])[3])[:3, 3]
            np.testing.assert_allclose(w, p + (q3 - 0.0156) * d, atol=1e-12)
            assert np.all(arm.joint_positions[:6] >= arm.features.lower[:6])
            assert np.all(arm.joint_positions[:6] <= arm.features.upper[:6])


def test_unreachable_move_raises_and_keeps_state(dvrk):
    arm = dvrk.arm("psm2")
    q_before = arm.joint_positions
    T = arm.tip_pose() @ trans(z=0.4)  # 40 cm further along the jaws: beyond the insertion stroke
    with pytest.raises(UnreachableTargetError, match="psm2.*insertion would be"):
        arm.move_to(T)
    np.testing.assert_array_equal(arm.joint_positions, q_before)


def test_set_joint_positions_checks_limits(dvrk):
    arm = dvrk.arm("psm1")
    with pytest.raises(ValueError, match="insertion = 0.3 m is outside"):
        arm.set_joint_positions(np.array([0, 0, 0.3, 0, 0, 0]))
    with pytest.raises(ValueError, match="jaw angle 2 rad"):
        arm.set_jaw(2.0)


def test_servo_small_step_is_exact_large_step_is_rate_limited(dvrk):
    arm = dvrk.arm("psm1")
    arm.home()
    q0 = arm.joint_positions[:6]
    # 1 mm deeper along the shaft: well within 0.2 m/s * 0.02 s = 4 mm per step
    _, d = arm.shaft_axis_world()
    target = trans(*(0.001 * d)) @ arm.tip_pose()
    arm.servo(target)
    assert pose_error(target, arm.tip_pose())[0] < 1e-9
    # 5 cm deeper: the insertion joint moves exactly 4 mm per step
    arm.home()
    target = trans(*(0.05 * d)) @ arm.tip_pose()
    arm.servo(target)
    assert arm.joint_positions[2] - q0[2] == pytest.approx(0.004, abs=1e-9)
    for _ in range(20):
        arm.servo(target)
    assert pose_error(target, arm.tip_pose())[0] < 1e-9


def test_jaw_open_close_and_key_points(dvrk):
    arm = dvrk.arm("psm1")
    L = arm.features.jaw_length_m
    arm.close()
    assert arm.jaw_closed and arm.jaw_angle_rad == 0.0
    a, b, base = arm.jaw_tip_points_world()
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(base, arm.tip_pose()[:3, 3])
    np.testing.assert_allclose(a - base, L * arm.tip_pose()[:3, 2], atol=1e-12)
    arm.open()
    assert not arm.jaw_closed and arm.jaw_angle_rad == pytest.approx(1.0)
    a, b, base = arm.jaw_tip_points_world()
    assert np.linalg.norm(a - b) == pytest.approx(2 * L * math.sin(0.5), abs=1e-12)
    # branch a opens toward +y of the tip frame
    assert (a - b) @ arm.tip_pose()[:3, 1] > 0
    mid = arm.jaw_midpoint_world()
    np.testing.assert_allclose(mid, base + 0.5 * L * math.cos(0.5) * arm.tip_pose()[:3, 2], atol=1e-12)
    arm.move_to(arm.tip_pose(), jaw=0.05)
    assert arm.jaw_closed  # below the 0.1 rad threshold


def test_camera_pose_looks_at_workspace_from_the_ecm(dvrk):
    T = dvrk.camera_pose()
    ecm = dvrk.config.ecm
    rcm = np.array(ecm.T_world_rcm.position_m)
    view = -rcm / np.linalg.norm(rcm)  # default ECM RCM looks at the world origin
    np.testing.assert_allclose(T[:3, 2], view, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], rcm + ecm.insertion_m * view, atol=1e-12)
    assert T[2, 1] < 0  # image y points down in the world
    assert T[:3, 0] @ np.array([1.0, 0, 0]) > 0.99  # PSM1 (+x) appears on the right


def test_single_arm_and_config_errors():
    r = get_robot("dvrk", arms=("psm2",))
    assert r.arm_names == ("psm2",)
    with pytest.raises(ConfigError, match="has no arm 'psm1'"):
        r.arm("psm1")
    with pytest.raises(ConfigError, match="q_home: insertion = 0.5"):
        PsmConfig(T_world_rcm=Pose(), q_home=(0, 0, 0.5, 0, 0, 0))
    with pytest.raises(ConfigError, match="arms"):
        DvrkConfig(arms=("psm3",))
