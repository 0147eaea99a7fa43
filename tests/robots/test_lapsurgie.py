"""The LapSurgie adapter: port-constrained IK, 7-DoF DLS arm, imprecise controller (no simulator)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from robot_samplers import sample_lapsurgie_targets

from flowkit.errors import ConfigError
from flowkit.robots import UnreachableTargetError, get_robot
from flowkit.robots.lapsurgie import CAMERA_VIEWS, LapSurgieConfig
from flowkit.robots.lapsurgie.kinematics_instrument import distance_point_to_line
from flowkit.robots.transforms import pose_error, rot_x, trans


@pytest.fixture(scope="module")
def lap():
    return get_robot("lapsurgie")


def test_home_pose_reaches_configured_tip(lap):
    for name in lap.arm_names:
        arm = lap.arm(name)
        np.testing.assert_allclose(arm.tip_pose()[:3, 3], arm.arm_cfg.home_tip_world_m, atol=1e-9)


def test_ik_round_trip_and_port_invariant_random_targets(lap, rng):
    for name in lap.arm_names:
        arm = lap.arm(name)
        arm.home()
        for T in sample_lapsurgie_targets(arm, rng, 25):
            arm.move_to(T)
            pe, re = pose_error(T, arm.tip_pose())
            assert pe < 1e-4 and math.degrees(re) < 0.1
            # The shaft line from the *arm's* forward kinematics passes through the port.
            p, d = arm.shaft_axis_world()
            assert distance_point_to_line(arm.remote_center_world(), p, d) < 1e-6
            q = arm.joint_positions
            assert np.all(q >= arm.features.lower - 1e-12) and np.all(q <= arm.features.upper + 1e-12)


def test_base_and_ports_differ_from_dvrk(lap):
    dvrk = get_robot("dvrk")
    for a, b in zip(lap.arm_names, dvrk.arm_names):
        assert np.linalg.norm(lap.arm(a).remote_center_world() - dvrk.arm(b).remote_center_world()) > 0.02


def test_unreachable_too_far_names_the_insertion(lap):
    arm = lap.arm("right")
    arm.home()
    T = arm.tip_pose() @ trans(z=0.5)  # 50 cm further along the jaws: beyond the 35 cm shaft
    with pytest.raises(UnreachableTargetError, match="right.*insertion depth"):
        arm.move_to(T)


def test_unreachable_wrist_names_the_instrument_joint(lap):
    arm = lap.arm("left")
    arm.home()
    # jaws bent 100 degrees away from the shaft: beyond the 80-degree instrument wrist
    T = arm.tip_pose() @ rot_x(math.radians(100.0))
    with pytest.raises(UnreachableTargetError, match="instrument_(pitch|yaw)"):
        arm.move_to(T)


def test_unreachable_arm_names_residual():
    # Port 1.2 m in front of the humanoid: shafts pass through it but the hands cannot get there.
    from flowkit.robots.lapsurgie import LapArmConfig

    far_cfg = LapArmConfig(side="right", port_world_m=(0.07, 0.8, 0.12), home_tip_world_m=(0.02, 0.9, 0.03))
    with pytest.raises(ConfigError, match="home_tip_world_m .* is unreachable.*arm cannot reach"):
        get_robot("lapsurgie", arms=("right",), right=far_cfg)


def test_lag_time_constant_is_measurable():
    tau, dt = 0.1, 0.02
    lap = get_robot("lapsurgie", lag_time_constant_s=tau, control_dt_s=dt)
    arm = lap.arm("right")
    T0 = arm.tip_pose()
    T1 = trans(0.01, 0.0, 0.0) @ T0  # 10 mm step in world x
    alpha = 1 - math.exp(-dt / tau)  # 0.1813
    for n in range(1, 6):
        arm.servo(T1)
        moved = arm.tip_pose()[0, 3] - T0[0, 3]
        assert moved == pytest.approx(0.01 * (1 - (1 - alpha) ** n), abs=1e-7)
    # after ~10 time constants the lag has settled
    for _ in range(50):
        arm.servo(T1)
    assert pose_error(T1, arm.tip_pose())[0] < 1e-5


def test_no_lag_no_noise_servo_is_exact():
    arm = get_robot("lapsurgie").arm("left")
    T1 = trans(0.0, 0.005, -0.004) @ arm.tip_pose()
    arm.servo(T1)
    assert pose_error(T1, arm.tip_pose())[0] < 1e-9


def test_bias_and_noise_statistics_and_seeding():
    def run(seed, noise_mm, bias=(0.0, 0.0, 0.0), n=300):
        arm = get_robot("lapsurgie", arms=("right",), noise_std_mm=noise_mm, tracking_bias_m=bias, seed=seed).arm("right")
        T = arm.tip_pose()
        errs = []
        for _ in range(n):
            arm.servo(T)
            errs.append(arm.tip_pose()[:3, 3] - T[:3, 3])
        return np.array(errs)

    e = run(0, 0.5)
    assert np.std(e, axis=0) * 1e3 == pytest.approx([0.5, 0.5, 0.5], rel=0.15)
    assert np.all(np.abs(np.mean(e, axis=0)) < 1e-4)
    np.testing.assert_array_equal(e, run(0, 0.5))  # seeded: reproducible
    assert not np.allclose(e, run(1, 0.5))
    b = run(0, 0.0, bias=(0.002, 0.0, -0.001), n=5)
    np.testing.assert_allclose(b, np.tile([0.002, 0.0, -0.001], (5, 1)), atol=1e-9)


def test_failed_servo_leaves_controller_state(lap):
    arm = get_robot("lapsurgie", lag_time_constant_s=0.1).arm("right")
    q = arm.joint_positions
    state = arm.tracker.filtered_pose
    with pytest.raises(UnreachableTargetError):
        arm.servo(arm.tip_pose() @ trans(z=3.0))  # even 18 % of the way (one lag step) is too deep
    np.testing.assert_array_equal(arm.joint_positions, q)
    np.testing.assert_array_equal(arm.tracker.filtered_pose, state)


def test_camera_views_and_config_validation():
    for name, pose in CAMERA_VIEWS.items():
        T = get_robot("lapsurgie", T_world_cam=pose).camera_pose()
        view = -T[:3, 3] / np.linalg.norm(T[:3, 3])
        assert T[:3, 2] @ view > 0.999, name  # looks at the workspace (world origin)
    with pytest.raises(ConfigError, match="lag_time_constant_s"):
        LapSurgieConfig(lag_time_constant_s=-1.0)
    with pytest.raises(ConfigError, match="noise_std_mm"):
        LapSurgieConfig(noise_std_mm=-0.1)
