"""Cubic B-spline smoothing of noisy known curves, gap handling, and the Eq. (1)-(2) flow targets."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.etl.stages.splines import SplinesBspline, SplinesBsplineConfig, flow_targets, segments

from .synth import make_ctx

MM = 1e-3


def _curve(T: int) -> np.ndarray:
    t = np.arange(T, dtype=float)
    return np.stack([20 * np.sin(t / 15), 10 * np.cos(t / 20), 0.2 * t], axis=1) * MM  # (T, 3) metres


def test_smoothing_error_well_below_noise():
    T, sigma = 120, 1.0 * MM
    truth = _curve(T)
    rng = np.random.default_rng(0)
    noisy = truth + rng.normal(0, sigma, truth.shape)
    inputs = {"lift3d": {"queries_obj_m": noisy[:, None].astype(np.float32), "visibility": np.ones((T, 1), bool)}}
    arrays, _ = SplinesBspline(SplinesBsplineConfig(noise_mm=1.0)).process(make_ctx(T), inputs)
    smooth = arrays["queries_smooth_m"][:, 0].astype(np.float64)
    assert arrays["coverage"].all()
    raw_rms = np.sqrt(np.mean((noisy - truth) ** 2))
    rms = np.sqrt(np.mean((smooth - truth) ** 2))
    assert raw_rms == pytest.approx(sigma, rel=0.15)
    assert rms < 0.4 * sigma  # well below the noise


def test_long_gaps_are_not_bridged_and_short_ones_are():
    T = 60
    truth = _curve(T)
    vis = np.ones(T, bool)
    vis[20:23] = False  # 3-frame gap: bridged
    vis[35:50] = False  # 15-frame gap: splits
    inputs = {"lift3d": {"queries_obj_m": truth[:, None].astype(np.float32), "visibility": vis[:, None]}}
    cfg = SplinesBsplineConfig(noise_mm=0.0, max_gap_frames=10, min_samples=6)
    arrays, _ = SplinesBspline(cfg).process(make_ctx(T), inputs)
    cov = arrays["coverage"][:, 0]
    expected = np.ones(T, bool)
    expected[35:50] = False
    np.testing.assert_array_equal(cov, expected)
    assert np.all(np.isnan(arrays["queries_smooth_m"][35:50, 0]))
    # s = 0 interpolates: the bridged short gap is close to the smooth truth
    np.testing.assert_allclose(arrays["queries_smooth_m"][20:23, 0], truth[20:23], atol=0.05 * MM)


def test_short_segments_are_dropped():
    assert [s.tolist() for s in segments(np.array([1, 1, 0, 0, 0, 1, 0, 1], bool), 2)] == [[0, 1], [5, 7]]
    T = 30
    vis = np.zeros(T, bool)
    vis[2:6] = True  # 4 samples < min_samples = 6, then a 4-frame gap > max_gap_frames = 2
    vis[10:30] = True
    q = _curve(T)[:, None].astype(np.float32)
    arrays, _ = SplinesBspline(SplinesBsplineConfig(min_samples=6, max_gap_frames=2)).process(
        make_ctx(T), {"lift3d": {"queries_obj_m": q, "visibility": vis[:, None]}}
    )
    np.testing.assert_array_equal(arrays["coverage"][:, 0], np.arange(T) >= 10)


def test_no_coverage_warns_with_episode():
    T = 10
    q = np.zeros((T, 2, 3), np.float32)
    _, out = SplinesBspline().process(make_ctx(T, episode="epX"), {"lift3d": {"queries_obj_m": q, "visibility": np.zeros((T, 2), bool)}})
    assert any("epX" in w for w in out.warnings)


def test_flow_targets_eq_1_2_by_hand():
    # one query moving +1 mm/frame along x, covered at t = 0..3 only, contact c_t = t / 10
    T = 5
    q = np.full((T, 1, 3), np.nan)
    q[:4, 0] = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]
    q *= MM
    c = (np.arange(T, dtype=float) / 10)[:, None]
    targets, valid = flow_targets(q, c, horizon=2)
    assert targets.shape == (5, 1, 2, 4) and valid.shape == (5, 1, 2)
    np.testing.assert_array_equal(valid[:, 0], [[1, 1], [1, 1], [1, 0], [0, 0], [0, 0]])
    np.testing.assert_allclose(targets[0, 0, 0], [1 * MM, 0, 0, 0.1], rtol=1e-6)  # y_{0,1}
    np.testing.assert_allclose(targets[0, 0, 1], [2 * MM, 0, 0, 0.2], rtol=1e-6)  # y_{0,2}
    np.testing.assert_allclose(targets[2, 0, 0], [1 * MM, 0, 0, 0.3], rtol=1e-6)  # y_{2,1}
    assert np.all(np.isnan(targets[2, 0, 1])) and np.all(np.isnan(targets[4]))


def test_config_validation():
    with pytest.raises(ConfigError, match="min_samples"):
        SplinesBsplineConfig(min_samples=3)
    with pytest.raises(ConfigError, match="noise_mm"):
        SplinesBsplineConfig(noise_mm=-1.0)


def test_noise_estimate_recovers_sigma_despite_motion():
    from flowkit.etl.stages.splines import estimate_noise_m

    T, sigma = 200, 0.3 * MM
    truth = _curve(T)
    truth[100:] += np.array([15.0, 0.0, 0.0]) * MM  # a sudden 15 mm jump (lift): the median ignores it
    noisy = truth + np.random.default_rng(1).normal(0, sigma, truth.shape)
    vis = np.ones(T, bool)
    vis[50:60] = False
    assert estimate_noise_m(noisy, vis) == pytest.approx(sigma, rel=0.2)
    assert np.isnan(estimate_noise_m(noisy, np.arange(T) < 3))


def test_estimated_noise_follows_the_data_better_than_a_fixed_overestimate():
    T, sigma = 120, 0.2 * MM
    truth = _curve(T)
    noisy = truth + np.random.default_rng(2).normal(0, sigma, truth.shape)
    inputs = {"lift3d": {"queries_obj_m": noisy[:, None].astype(np.float32), "visibility": np.ones((T, 1), bool)}}
    rms = {}
    for name, cfg in {
        "estimated": SplinesBsplineConfig(noise_mm=0.01, estimate_noise=True),
        "fixed_1mm": SplinesBsplineConfig(noise_mm=1.0, estimate_noise=False),
    }.items():
        smooth = SplinesBspline(cfg).process(make_ctx(T), inputs)[0]["queries_smooth_m"][:, 0].astype(np.float64)
        rms[name] = np.sqrt(np.mean((smooth - truth) ** 2))
    assert rms["estimated"] < 0.6 * sigma  # smoothed below the noise
    assert rms["estimated"] < 0.5 * rms["fixed_1mm"]  # a 5x overestimated sigma bends the curve


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_rigid_fit_recovers_a_known_motion():
    from flowkit.geometry.rigid import rigid_fit

    src = np.random.default_rng(3).normal(0, 10 * MM, (8, 3))
    R0, t0 = _rot_z(0.3), np.array([1.0, -2.0, 0.5]) * MM
    R, t, rms = rigid_fit(src, src @ R0.T + t0)
    np.testing.assert_allclose(R, R0, atol=1e-9)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    assert rms < 1e-12
    with pytest.raises(ValueError, match="rigid_fit"):
        rigid_fit(src[:2], src[:2])


def test_predict_occluded_follows_a_rigid_object_and_refuses_a_deforming_one():
    from flowkit.etl.stages.splines import predict_occluded

    T, K = 10, 12
    base = np.random.default_rng(4).normal(0, 10 * MM, (K, 3))
    q = np.stack([base @ _rot_z(0.05 * t).T + np.array([0.5 * t, 0.0, 0.0]) * MM for t in range(T)])
    vis = np.ones((T, K), bool)
    vis[4:, 0] = False  # query 0 occluded from frame 4 on (last seen at 3)
    vis[:2, 1] = False  # query 1 occluded at the start (first seen at 2)
    filled, pred = predict_occluded(q, vis, min_support=6, rigid_tol_m=0.5 * MM, neighbors=8)
    np.testing.assert_array_equal(pred, ~vis)
    np.testing.assert_allclose(filled, q, atol=1e-9)  # exact for a rigid motion
    # every other query moves independently: no rigid motion fits, nothing is predicted
    wobble = q + np.random.default_rng(5).normal(0, 3 * MM, q.shape)
    _, pred = predict_occluded(wobble, vis, min_support=6, rigid_tol_m=0.5 * MM, neighbors=8)
    assert not pred.any()


def test_predicted_samples_extend_coverage_but_not_visibility():
    T, K = 30, 8
    base = np.random.default_rng(6).normal(0, 10 * MM, (K, 3))
    q = np.stack([base + np.array([0.3 * t, 0.0, 0.0]) * MM for t in range(T)]).astype(np.float32)
    vis = np.ones((T, K), bool)
    vis[12:, 0] = False  # lost for 18 frames > max_gap_frames: not covered without prediction
    inputs = {"lift3d": {"queries_obj_m": np.where(vis[..., None], q, np.nan), "visibility": vis}}
    off, _ = SplinesBspline(SplinesBsplineConfig()).process(make_ctx(T), inputs)
    on, out = SplinesBspline(SplinesBsplineConfig(predict_occluded=True)).process(make_ctx(T), inputs)
    assert not off["coverage"][12:, 0].any()
    assert on["coverage"][:, 0].all()
    np.testing.assert_allclose(on["queries_smooth_m"][:, 0], q[:, 0], atol=0.05 * MM)
    assert out.meta["predicted_fraction"] == pytest.approx(18 / (T * K))


def test_the_jaw_carry_covers_a_lifted_query_and_says_so():
    # Two queries seen for 10 frames, then lost while a closed jaw 1 mm from query 0 lifts 1 mm a frame; query 1 is
    # 30 mm away. With carry_radius_mm = 6 the spline covers query 0 up with the jaw; off, it ends at frame 9.
    from flowkit.errors import StageError

    T = 24
    q = np.zeros((T, 2, 3))
    q[:, 1, 0] = 0.03
    vis = np.zeros((T, 2), bool)
    vis[:10] = True
    q[10:] = np.nan
    jaw = np.zeros((T, 1, 3))
    jaw[:, 0, 0] = 0.001
    jaw[10:, 0, 2] = 0.001 * np.arange(1, T - 9)
    closed = np.zeros((T, 1), bool)
    closed[8:] = True
    inputs = {"lift3d": {"queries_obj_m": q.astype(np.float32), "visibility": vis},
              "tools": {"jaw_midpoint_obj_m": jaw, "jaw_closed": closed}}
    off, _ = SplinesBspline(SplinesBsplineConfig()).process(make_ctx(T), inputs)
    assert not off["coverage"][10:].any() and not off["carried"].any()
    on, out = SplinesBspline(SplinesBsplineConfig(carry_radius_mm=6.0)).process(make_ctx(T), inputs)
    assert on["carried"][10:, 0].all() and not on["carried"][:, 1].any() and not on["carried"][:10].any()
    assert on["coverage"][:, 0].all() and not on["coverage"][10:, 1].any()
    np.testing.assert_allclose(on["queries_smooth_m"][15:20, 0, 2], 0.001 * np.arange(6, 11), atol=3e-4)
    assert out.meta["carried_fraction"] == pytest.approx(14 / 48)
    with pytest.raises(StageError, match="carry_radius_mm.*tools stage before splines"):
        SplinesBspline(SplinesBsplineConfig(carry_radius_mm=6.0)).process(make_ctx(T), {"lift3d": inputs["lift3d"]})
