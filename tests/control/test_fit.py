"""Eq. (10)-(11): the weighted rigid fit on exact motions, zero-weighted outliers and degenerate supports."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flowkit.control.fit import contact_weights, minimal_rotation, weighted_rigid_fit

MM = 1e-3


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_contact_weights_eq11_by_hand():
    np.testing.assert_allclose(contact_weights([1.0, 3.0]), [0.25, 0.75])
    np.testing.assert_allclose(contact_weights([0.2, 0.6, 0.2, 0.0]), [0.2, 0.6, 0.2, 0.0])
    np.testing.assert_allclose(contact_weights([-0.1, 0.5]), [0.0, 1.0])  # negatives count as 0
    with pytest.raises(ValueError, match="sum to 0"):
        contact_weights([0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        contact_weights([np.nan, 1.0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_exact_rigid_motion_about_p_t(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    u = rng.normal(size=3) * 5 * MM
    p = rng.normal(size=3) * 20 * MM
    q_t = rng.normal(size=(12, 3)) * 10 * MM
    q_th = p + u + (q_t - p) @ R.T  # Eq. (10) with zero residual
    fit = weighted_rigid_fit(q_t, q_th, rng.uniform(0.1, 1.0, 12), p)
    np.testing.assert_allclose(fit.dR, R, atol=1e-9)
    np.testing.assert_allclose(fit.du, u, atol=1e-12)
    assert not fit.rank_deficient
    assert fit.residual_m < 1e-12


def test_zero_weights_drop_outliers_exactly():
    rng = np.random.default_rng(5)
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    u = np.array([1.0, -2.0, 0.5]) * MM
    p = np.array([0.0, 0.0, 30.0]) * MM
    q_t = rng.normal(size=(10, 3)) * 8 * MM
    q_th = p + u + (q_t - p) @ R.T
    q_th[7:] += rng.normal(size=(3, 3)) * 20 * MM  # three outliers, far off the rigid motion
    w = np.array([0.9, 0.8, 0.7, 0.6, 0.9, 0.5, 0.8, 0.0, 0.0, 0.0])
    fit = weighted_rigid_fit(q_t, q_th, w, p)
    np.testing.assert_allclose(fit.dR, R, atol=1e-9)
    np.testing.assert_allclose(fit.du, u, atol=1e-12)
    # The same outliers with weight: the answer moves (so the test above depends on Eq. 11 weighting).
    fit_bad = weighted_rigid_fit(q_t, q_th, np.where(w > 0, w, 0.5), p)
    assert np.linalg.norm(fit_bad.du - u) > 1 * MM


def test_pivot_only_splits_the_same_motion():
    rng = np.random.default_rng(3)
    q_t = rng.normal(size=(8, 3)) * 5 * MM
    q_th = q_t + rng.normal(size=(8, 3)) * 1 * MM  # not rigid: a least-squares answer
    w = rng.uniform(0.2, 1.0, 8)
    p1, p2 = np.array([0.0, 0.0, 0.02]), np.array([0.01, -0.03, 0.05])
    f1, f2 = weighted_rigid_fit(q_t, q_th, w, p1), weighted_rigid_fit(q_t, q_th, w, p2)
    np.testing.assert_allclose(f1.dR, f2.dR, atol=1e-12)
    # x -> p + u + R (x - p) is the same map: u2 - u1 = (I - R)(p1 - p2)
    np.testing.assert_allclose(f2.du - f1.du, (np.eye(3) - f1.dR) @ (p1 - p2), atol=1e-12)
    assert f1.residual_m == pytest.approx(f2.residual_m, abs=1e-12)


def _needle_line(reverse: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.array([-3.0, -1.5, 0.0, 1.5, 3.0]) * MM
    q_t = np.array([10.0, 5.0, 0.0]) * MM + s[:, None] * np.array([1.0, 0.0, 0.0])
    # The true motion swings the line 30 deg about z AND spins it 50 deg about itself (unobservable).
    R_true = _rz(30.0) @ Rotation.from_euler("x", 50.0, degrees=True).as_matrix()
    t = np.array([0.0, 2.0, 1.0]) * MM
    q_th = q_t @ R_true.T + t
    if reverse:
        q_t, q_th = q_t[::-1].copy(), q_th[::-1].copy()
    return q_t, q_th, t


@pytest.mark.parametrize("reverse", [False, True])
def test_collinear_support_uses_minimal_rotation_without_spin_or_flip(reverse):
    q_t, q_th, _ = _needle_line(reverse)
    p = np.array([0.0, 0.0, 20.0]) * MM
    w = np.array([0.2, 0.5, 1.0, 0.5, 0.2])
    fit = weighted_rigid_fit(q_t, q_th, w, p)
    assert fit.rank_deficient
    # The documented fallback: the minimal rotation x -> (cos30, sin30, 0), i.e. exactly Rz(30 deg),
    # whatever the row order (a reversed line must not give the 180-degree-flipped answer).
    np.testing.assert_allclose(fit.dR, _rz(30.0), atol=1e-9)
    rotvec = Rotation.from_matrix(fit.dR).as_rotvec()
    assert abs(rotvec @ np.array([1.0, 0.0, 0.0])) < 1e-9  # no rotation about the line
    # The line's points themselves are reproduced exactly.
    np.testing.assert_allclose(p + fit.du + (q_t - p) @ fit.dR.T, q_th, atol=1e-12)
    assert fit.residual_m < 1e-12


def test_nearly_collinear_is_finite_and_falls_back():
    q_t, q_th, _ = _needle_line(False)
    q_t = q_t + np.array([[0, 0, 0], [0, 1e-6, 0], [0, 0, 0], [0, -1e-6, 0], [0, 0, 0]])
    fit = weighted_rigid_fit(q_t, q_th, np.ones(5), np.zeros(3))
    assert fit.rank_deficient
    assert np.all(np.isfinite(fit.dR)) and np.all(np.isfinite(fit.du))
    np.testing.assert_allclose(fit.dR, _rz(30.0), atol=1e-3)


def test_two_points_are_collinear():
    q_t = np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]]) * MM
    q_th = q_t @ _rz(-90.0).T  # y -> +x
    fit = weighted_rigid_fit(q_t, q_th, [1.0, 1.0], np.zeros(3))
    assert fit.rank_deficient
    np.testing.assert_allclose(fit.dR, _rz(-90.0), atol=1e-9)


@pytest.mark.parametrize("n", [1, 4])
def test_single_point_or_coincident_points_is_pure_translation(n):
    q_t = np.tile([1.0, 2.0, 3.0], (n, 1)) * MM
    q_th = q_t + np.array([0.5, -0.5, 2.0]) * MM
    fit = weighted_rigid_fit(q_t, q_th, np.ones(n), np.array([0.0, 0.0, 0.01]))
    assert fit.rank_deficient
    np.testing.assert_array_equal(fit.dR, np.eye(3))
    np.testing.assert_allclose(fit.du, [0.5e-3, -0.5e-3, 2e-3], atol=1e-15)


def test_zero_total_weight_raises_for_the_caller_to_hold():
    q = np.eye(3)
    with pytest.raises(ValueError, match="sum to 0"):
        weighted_rigid_fit(q, q, np.zeros(3), np.zeros(3))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        weighted_rigid_fit(np.zeros((3, 2)), np.zeros((3, 2)), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="weights"):
        weighted_rigid_fit(np.eye(3), np.eye(3), np.ones(2), np.zeros(3))


def test_minimal_rotation_known_answer():
    R = minimal_rotation(np.array([1.0, 0, 0]), np.array([0.0, 1.0, 0]))
    np.testing.assert_allclose(R, _rz(90.0), atol=1e-12)
    np.testing.assert_array_equal(minimal_rotation(np.array([0, 0, 1.0]), np.array([0, 0, 1.0])), np.eye(3))


@pytest.mark.parametrize("axis", ["y", "z"])
def test_collinear_fallback_is_the_shorter_swing_of_the_unsigned_line(axis):
    # Swings up to 85 deg are recovered exactly. Beyond 90 deg the line (which has no sign) is closer to
    # the opposite swing: the fallback takes that one (deg - 180), never the 180-degree-flipped answer.
    s = np.linspace(-3.0, 3.0, 7) * MM
    q_t = s[:, None] * np.array([1.0, 0.0, 0.0])
    for deg in np.arange(-85.0, 86.0, 17.0):
        R_true = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
        fit = weighted_rigid_fit(q_t, q_t @ R_true.T, np.ones(7), np.zeros(3))
        np.testing.assert_allclose(fit.dR, R_true, atol=1e-9, err_msg=f"{axis} {deg} deg")
    for deg in (100.0, 135.0, 170.0):
        R_true = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
        fit = weighted_rigid_fit(q_t, q_t @ R_true.T, np.ones(7), np.zeros(3))
        shorter = Rotation.from_euler(axis, deg - 180.0, degrees=True).as_matrix()
        np.testing.assert_allclose(fit.dR, shorter, atol=1e-9, err_msg=f"{axis} {deg} deg")
