"""A commanded pose a hair beyond an arm's joint limits is executed at the limit (when the driver asks for it, as
deploy does); one far beyond stays unreachable; the scripted expert's default is to refuse both."""

import numpy as np
import pytest

from flowkit.deploy.rollout import SATURATE_MAX_POSITION_M, SATURATE_MAX_ROTATION_RAD
from flowkit.errors import UnreachableTargetError
from flowkit.robots import get_robot
from flowkit.robots.transforms import pose_error


def _arm(robot: str):
    r = get_robot(robot)
    return r.arm(r.arm_names[0])


def _target_past_limit(arm, past_rad: float) -> np.ndarray:
    """The tip pose with the last non-jaw joint (a wrist joint on both robots) ``past_rad`` beyond its limit."""
    q = np.asarray(arm.joint_positions[:-1], float).copy()
    j = len(q) - 1
    q[j] = arm.features.upper[j] + past_rad
    return arm.forward_tip(q)


@pytest.mark.parametrize("robot", ["dvrk", "lapsurgie"])
def test_nearest_pose_within_limits_of_a_target_just_past_a_wrist_limit_is_reachable_and_close(robot):
    arm = _arm(robot)
    T = _target_past_limit(arm, 0.01)
    assert not arm.solve_ik(T).success  # the target really is beyond the limits
    T_sat = arm.nearest_pose_within_limits(T)
    assert T_sat is not None and arm.solve_ik(T_sat).success
    pe, re = pose_error(T, T_sat)
    assert 0 < re <= 0.02 and pe <= 1e-3


@pytest.mark.parametrize("robot", ["dvrk", "lapsurgie"])
def test_servo_saturates_only_when_asked_and_only_within_the_tolerance(robot):
    arm = _arm(robot)
    near, far = _target_past_limit(arm, 0.01), _target_past_limit(arm, 0.6)
    with pytest.raises(UnreachableTargetError):
        arm.servo(near)  # default: the expert's targets must be reachable
    arm.saturate_at_limits(SATURATE_MAX_POSITION_M, SATURATE_MAX_ROTATION_RAD)
    q_before = arm.joint_positions.copy()
    with pytest.raises(UnreachableTargetError):
        arm.servo(far)
    assert np.array_equal(arm.joint_positions, q_before) and arm.saturated_steps == 0  # state unchanged
    for _ in range(40):  # LapSurgie's imprecise controller lags: several steps toward the target
        arm.servo(near)
    f = arm.features
    q = arm.joint_positions[:-1]
    assert arm.saturated_steps >= 1
    assert np.all(q <= f.upper[:-1] + 1e-9) and np.all(q >= f.lower[:-1] - 1e-9)
    assert pose_error(near, arm.tip_pose())[1] <= SATURATE_MAX_ROTATION_RAD


def _approach(arm, z_angle_from_shaft_deg: float):
    """Pre-grasp, grasp and close poses for a grasp point 10 mm below the jaw midpoint, approach axis tilted
    ``z_angle_from_shaft_deg`` away from the arm's shaft direction."""
    from scipy.spatial.transform import Rotation

    tip = arm.tip_pose()
    half = 0.5 * arm.features.jaw_length_m
    g = tip[:3, 3] + half * tip[:3, 2] + np.array([0.0, 0.0, -0.01])
    shaft = g - arm.remote_center_world()
    shaft /= np.linalg.norm(shaft)
    perp = np.cross(shaft, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    z = Rotation.from_rotvec(perp * np.deg2rad(z_angle_from_shaft_deg)).apply(shaft)
    x = perp - (perp @ z) * z
    x /= np.linalg.norm(x)

    def pose(standoff):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
        T[:3, 3] = g - (half + standoff) * z
        return T

    return g, shaft, [pose(0.01), pose(0.0), pose(0.0)]


def test_an_approach_the_wrist_cannot_bend_to_is_tilted_toward_the_shaft_about_the_grasp_point():
    from flowkit.deploy.rollout import APPROACH_TURNS_RAD, _turned, reachable_approach
    from flowkit.sim.tasks.base import path_reachable

    arm = _arm("dvrk")
    g, shaft, poses = _approach(arm, 90.0)  # 90 deg from the shaft: no turn about the approach axis can follow it
    assert not any(path_reachable(arm, [_turned(T, a) for T in poses], samples=24) for a in APPROACH_TURNS_RAD)
    out = reachable_approach(arm, poses)
    assert path_reachable(arm, out, samples=24)
    half = 0.5 * arm.features.jaw_length_m
    np.testing.assert_allclose(out[-1][:3, 3] + half * out[-1][:3, 2], g, atol=1e-9)  # same grasp point
    def angle(T):
        return np.degrees(np.arccos(np.clip(T[:3, 2] @ shaft, -1, 1)))

    assert 50.0 < angle(out[-1]) < 90.0  # tilted toward the shaft, by at most the largest extra tilt (30 deg)
    _, _, hopeless = _approach(arm, 130.0)
    assert reachable_approach(arm, hopeless) == hopeless  # unchanged: executing it reports the failure

