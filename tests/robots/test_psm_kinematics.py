"""PSM kinematics (pure numpy): known-answer FK, IK round trip, the RCM invariant, limits."""

from __future__ import annotations

import math

import numpy as np
from robot_samplers import sample_psm_joints

from flowkit.robots.dvrk.kinematics_psm import (
    LOWER,
    UPPER,
    dh_frames,
    fk_rcm_tip,
    ik_rcm_tip,
    shaft_direction_rcm,
)
from flowkit.robots.transforms import pose_error

# Tip orientation at q = 0 (RCM frame): tip z along the shaft (-z_rcm), tip x = +y_rcm, tip y = +x_rcm.
R_ZERO = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def test_fk_zero_joints_by_hand():
    # Along the shaft (-z_rcm) the wrist-pitch axis sits at q3 - 0.4318 + 0.4162 = -0.0156 m, i.e. 15.6 mm
    # *behind* the RCM (z = +0.0156); the 9.1 mm pitch-to-yaw link continues along the shaft, so the tip
    # is at z = 0.0156 - 0.0091 = +0.0065 m.
    T = fk_rcm_tip(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 0.0065], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], R_ZERO, atol=1e-12)


def test_fk_pure_insertion_by_hand():
    # q3 = 0.1: tip at (0.1 - 0.0065) = 0.0935 m along -z_rcm; orientation unchanged.
    T = fk_rcm_tip(np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, -0.0935], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], R_ZERO, atol=1e-12)


def test_fk_pure_yaw_by_hand():
    # Yaw turns the whole instrument about the yaw axis z1 = -y_rcm: shaft (sin q1, 0, -cos q1); with
    # q3 = 0.2 the tip is (0.2 - 0.0065) = 0.1935 m along it; R = RotY(-q1) @ R_ZERO.
    q1 = 0.3
    T = fk_rcm_tip(np.array([q1, 0.0, 0.2, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, 3], 0.1935 * np.array([math.sin(q1), 0.0, -math.cos(q1)]), atol=1e-12)
    c, s = math.cos(q1), math.sin(q1)
    np.testing.assert_allclose(T[:3, :3], np.array([[0, c, s], [1, 0, 0], [0, s, -c]]), atol=1e-12)


def test_fk_pure_pitch_by_hand():
    # Pitch tilts the shaft toward -y_rcm: (0, -sin q2, -cos q2).
    q2 = -0.4
    T = fk_rcm_tip(np.array([0.0, q2, 0.15, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, 3], 0.1435 * np.array([0.0, -math.sin(q2), -math.cos(q2)]), atol=1e-12)


def test_fk_wrist_pitch_by_hand():
    # q3 = 0.1: wrist-pitch point at z = -(0.1 - 0.0156) = -0.0844. The pitch axis is z5 = -x_rcm, so
    # q5 = 0.5 swings the 9.1 mm link from -z toward -y: tip = (0, -0.0091 sin 0.5, -0.0844 - 0.0091 cos 0.5).
    T = fk_rcm_tip(np.array([0.0, 0.0, 0.1, 0.0, 0.5, 0.0]))
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.0091 * math.sin(0.5), -0.0844 - 0.0091 * math.cos(0.5)],
                               atol=1e-12)
    # the jaws (tip z) point along the wrist link
    np.testing.assert_allclose(T[:3, 2], [0.0, -math.sin(0.5), -math.cos(0.5)], atol=1e-12)


def test_shaft_direction_formula_matches_dh(rng):
    for q in sample_psm_joints(rng, 20):
        np.testing.assert_allclose(dh_frames(q)[2][:3, 2], shaft_direction_rcm(q[0], q[1]), atol=1e-12)


def test_ik_round_trip_random_targets(rng):
    qs = sample_psm_joints(rng, 300)
    for q in qs:
        T = fk_rcm_tip(q)
        sol = ik_rcm_tip(T, np.zeros(6))
        assert sol.success, sol.message
        pe, re = pose_error(T, fk_rcm_tip(sol.q))
        assert pe < 1e-4 and math.degrees(re) < 0.1  # spec: 0.1 mm, 0.1 deg
        assert pe < 1e-9 and re < 1e-9  # closed form: in fact exact
        assert np.all(sol.q >= LOWER) and np.all(sol.q <= UPPER)


def test_ik_prefers_solution_nearest_the_seed(rng):
    q = np.array([0.2, -0.1, 0.12, 2.0, 0.3, -0.2])
    sol = ik_rcm_tip(fk_rcm_tip(q), q + 0.01)
    np.testing.assert_allclose(sol.q, q, atol=1e-9)
    # roll has a 2 pi alias within its +-4.538 limits: the seed picks it
    q_alias = q.copy()
    q_alias[3] -= 2 * math.pi
    sol = ik_rcm_tip(fk_rcm_tip(q), q_alias)
    np.testing.assert_allclose(sol.q, q_alias, atol=1e-9)


def test_rcm_invariant_random_targets(rng):
    # The shaft line (through DH frames 3 and 4, both on the shaft) passes through the RCM (origin).
    for q in sample_psm_joints(rng, 100):
        sol = ik_rcm_tip(fk_rcm_tip(q), np.zeros(6))
        f = dh_frames(sol.q)
        a, b = f[2][:3, 3], f[3][:3, 3]
        d = (b - a) / np.linalg.norm(b - a)
        dist = np.linalg.norm(-a - (-a @ d) * d)
        assert dist < 1e-6


def test_unreachable_too_deep_names_insertion():
    T = fk_rcm_tip(np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0]))
    T[:3, 3] *= 3.0  # 0.58 m from the RCM: beyond the 0.24 m insertion
    sol = ik_rcm_tip(T, np.zeros(6))
    assert not sol.success and "insertion" in sol.message and "0.24" in sol.message


def test_unreachable_sideways_names_yaw():
    # A target reachable only with the shaft swung 2.5 rad about the yaw axis (limit 1.588 rad).
    q = np.array([2.5, 0.0, 0.15, 0.0, 0.0, 0.0])
    sol = ik_rcm_tip(fk_rcm_tip(q), np.zeros(6))
    assert not sol.success and "outer_yaw" in sol.message


def test_least_squares_fallback_converges_from_a_nearby_seed():
    # The closed form has one degenerate geometry (wrist-yaw axis through the RCM, outside the joint
    # limits in practice); its bounded least-squares fallback must still solve ordinary poses.
    from flowkit.robots.dvrk.kinematics_psm import _least_squares

    q = np.array([0.1, 0.2, 0.1, 0.3, 0.4, -0.2])
    q_ls, _ = _least_squares(fk_rcm_tip(q), q + 0.05)
    pe, re = pose_error(fk_rcm_tip(q), fk_rcm_tip(q_ls))
    assert pe < 1e-7 and re < 1e-6
