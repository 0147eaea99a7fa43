"""Generated URDFs in pybullet DIRECT: link frames equal the numpy FK; state is mirrored; bodies removed."""

from __future__ import annotations

import numpy as np
import pytest
from robot_samplers import sample_lapsurgie_targets, sample_psm_joints

from flowkit.robots import get_robot
from flowkit.robots.transforms import pose_error

p = pytest.importorskip("pybullet")


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def test_psm_urdf_tip_equals_numpy_fk(client, rng):
    robot = get_robot("dvrk")
    robot.connect(client)
    assert robot.is_connected
    for name in robot.arm_names:
        arm = robot.arm(name)
        for q in sample_psm_joints(rng, 40):
            jaw = rng.uniform(-0.6, 1.3)
            arm.set_joint_positions(np.append(q, jaw))
            pe, re = pose_error(arm.tip_pose(), arm.body.link_pose_world("tip"))
            assert pe < 1e-6 and re < 1e-5  # pybullet hands back float32 quaternions
            # the jaw branch links carry half the jaw angle each about the tip x axis
            if jaw >= 0:  # (negative angles are drawn closed by jaw_tip_points_world)
                Ta = arm.body.link_pose_world("jaw_a")
                a_tip = Ta[:3, 3] + arm.features.jaw_length_m * Ta[:3, 2]
                np.testing.assert_allclose(a_tip, arm.jaw_tip_points_world()[0], atol=1e-6)
        sim_q = arm.body.read_joint_positions()
        assert sim_q["insertion"] == pytest.approx(arm.joint_positions[2])
        assert sim_q["jaw_a"] == pytest.approx(0.5 * arm.jaw_angle_rad)


def test_lapsurgie_urdf_tip_and_port_in_pybullet(client, rng):
    robot = get_robot("lapsurgie")
    robot.connect(client)
    for name in robot.arm_names:
        arm = robot.arm(name)
        for T in sample_lapsurgie_targets(arm, rng, 10):
            arm.move_to(T)
            pe, re = pose_error(T, arm.body.link_pose_world("tip"))
            assert pe < 1e-6 and re < 1e-5
            G = arm.body.link_pose_world("grip")  # the shaft axis as pybullet sees it
            v = arm.remote_center_world() - G[:3, 3]
            assert np.linalg.norm(v - (v @ G[:3, 2]) * G[:3, 2]) < 1e-6


def test_state_survives_physics_steps_and_disconnect_removes_bodies(client):
    robot = get_robot("dvrk")
    robot.connect(client)
    n = p.getNumBodies(physicsClientId=client)
    assert n == 2
    arm = robot.arm("psm1")
    arm.open()
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    for _ in range(50):
        p.stepSimulation(physicsClientId=client)
    assert pose_error(arm.tip_pose(), arm.body.link_pose_world("tip"))[0] < 1e-4  # motors hold the pose
    assert arm.jaw_link_indices is not None and arm.body_id is not None
    robot.disconnect()
    assert p.getNumBodies(physicsClientId=client) == 0 and arm.body_id is None
    robot.connect(client)  # reconnecting works and mirrors the current state
    assert pose_error(arm.tip_pose(), arm.body.link_pose_world("tip"))[0] < 1e-6
