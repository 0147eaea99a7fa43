"""Known-answer tests of rectification, disparity -> depth and disparity -> 3D."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flowkit.calib import Rectification, StereoCalibration, compute_rectification
from flowkit.errors import CalibrationError

from .rigs import HEIGHT, WIDTH, ideal_rig, make_rig, project, scene_points

_ITER = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def _rectify_points(uv: np.ndarray, K, D, R, P) -> np.ndarray:
    out = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, D, R, P, _ITER)
    return out.reshape(-1, 2)


def test_rectified_rows_agree_and_disparity_gives_true_depth(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    X_left = scene_points(60)
    uv_l, uv_r = project(rig, X_left)
    assert np.all((uv_l >= 0) & (uv_l < (WIDTH, HEIGHT)))  # the scene is really in view
    assert np.all((uv_r >= 0) & (uv_r < (WIDTH, HEIGHT)))
    # The raw rows differ (the rig is rotated), so agreement below is the rectification's doing.
    assert np.max(np.abs(uv_l[:, 1] - uv_r[:, 1])) > 1.0

    rl = _rectify_points(uv_l, rig.K1, rig.D1, rect.R1, rect.P1)
    rr = _rectify_points(uv_r, rig.K2, rig.D2, rect.R2, rect.P2)
    assert np.max(np.abs(rl[:, 1] - rr[:, 1])) < 0.01

    disparity_px = rl[:, 0] - rr[:, 0]
    X_rect = X_left @ rect.R1.T  # x_rect = R1 @ x_left
    depth_m = rect.depth_from_disparity(disparity_px)
    np.testing.assert_allclose(depth_m, X_rect[:, 2], rtol=1e-6)

    points = rect.points_from_disparity(disparity_px, uv=rl)
    assert points.shape == (60, 3)
    np.testing.assert_allclose(points, X_rect, rtol=1e-6, atol=1e-9)


def test_baseline_and_rectified_intrinsics(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    assert rect.baseline_m == pytest.approx(rig.baseline_m, rel=1e-12)
    assert rect.K_rect[0, 0] == rect.K_rect[1, 1] > 0
    np.testing.assert_array_equal(rect.P1[:, :3], rect.K_rect)
    np.testing.assert_array_equal(rect.P2[:, :3], rect.K_rect)  # CALIB_ZERO_DISPARITY: same cx
    assert rect.P2[0, 3] == pytest.approx(-rect.K_rect[0, 0] * rig.baseline_m, rel=1e-12)
    # The rectified right centre sits on the rectified x axis: R2 @ T = (-B, 0, 0).
    np.testing.assert_allclose(rect.R2 @ rig.T, [-rig.baseline_m, 0.0, 0.0], atol=1e-12)


def _render_blob(size: tuple[int, int], uv: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    blob = np.exp(-((u - uv[0]) ** 2 + (v - uv[1]) ** 2) / (2 * sigma**2))
    return np.round(blob * 250).astype(np.uint8)


def _centroid(img: np.ndarray) -> np.ndarray:
    w = img.astype(np.float64)
    w[w < 0.1 * w.max()] = 0.0
    v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


def test_image_remap_puts_a_known_point_on_one_row(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    X = np.array([[0.012, -0.008, 0.07]])  # left frame, metres
    uv_l, uv_r = project(rig, X)
    raw_l = np.dstack([_render_blob(rig.image_size, uv_l[0])] * 3)  # colour, as video frames are
    raw_r = np.dstack([_render_blob(rig.image_size, uv_r[0])] * 3)
    assert abs(uv_l[0, 1] - uv_r[0, 1]) > 1.0

    out_l, out_r = rect.rectify(raw_l, raw_r)
    assert out_l.shape == raw_l.shape and out_l.dtype == np.uint8
    c_l, c_r = _centroid(out_l[..., 0]), _centroid(out_r[..., 0])

    x_rect = rect.R1 @ X[0]
    expected_l = rect.K_rect @ (x_rect / x_rect[2])
    np.testing.assert_allclose(c_l, expected_l[:2], atol=0.5)
    assert abs(c_l[1] - c_r[1]) < 0.5
    expected_disparity = rect.K_rect[0, 0] * rect.baseline_m / x_rect[2]
    assert c_l[0] - c_r[0] == pytest.approx(expected_disparity, abs=0.5)


def test_rectify_rejects_wrong_image_size(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    ok = np.zeros((HEIGHT, WIDTH), np.uint8)
    with pytest.raises(CalibrationError) as e:
        rect.rectify(ok, np.zeros((480, 640), np.uint8))
    msg = str(e.value)
    assert "right image is 640x480 but calibration says 320x240" in msg
    assert "rig.yaml: image_size" in msg


def test_depth_from_disparity_known_answer() -> None:
    rect = compute_rectification(ideal_rig(f=500.0, baseline_m=0.005))
    assert rect.K_rect[0, 0] == pytest.approx(500.0, rel=1e-12)  # nothing to undistort: f is kept
    d = np.array([10.0, 20.0, 0.0, -3.0, np.nan])
    depth = rect.depth_from_disparity(d)
    np.testing.assert_allclose(depth[:2], [0.25, 0.125], rtol=1e-12)
    assert np.all(np.isnan(depth[2:]))
    assert depth.dtype == np.float64
    d32 = rect.depth_from_disparity(np.full((2, 3), 10.0, np.float32))
    assert d32.dtype == np.float32 and d32.shape == (2, 3)
    np.testing.assert_allclose(d32, 0.25, rtol=1e-6)


def test_dense_points_match_opencv_reproject_with_Q(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    rng = np.random.default_rng(1)
    disp = rng.uniform(5.0, 40.0, (HEIGHT, WIDTH)).astype(np.float32)
    disp[10, 20] = 0.0
    disp[11, 21] = -1.0
    disp[12, 22] = np.nan
    points = rect.points_from_disparity(disp)
    assert points.shape == (HEIGHT, WIDTH, 3) and points.dtype == np.float32
    assert np.all(np.isnan(points[[10, 11, 12], [20, 21, 22]]))
    ref = cv2.reprojectImageTo3D(disp, rect.Q)
    valid = np.isfinite(disp) & (disp > 0)
    np.testing.assert_allclose(points[valid], ref[valid], rtol=1e-4, atol=1e-7)
    # Known answer at one pixel: d = 10 px at the principal point is straight ahead at fB/10.
    cx, cy = rect.K_rect[0, 2], rect.K_rect[1, 2]
    p = rect.points_from_disparity(np.array([10.0]), uv=np.array([[cx, cy]]))
    np.testing.assert_allclose(p, [[0.0, 0.0, rect.K_rect[0, 0] * rect.baseline_m / 10.0]], atol=1e-15)


def test_points_from_disparity_shape_errors(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    with pytest.raises(Exception, match="uv has shape"):
        rect.points_from_disparity(np.ones(3), uv=np.ones((4, 2)))
    with pytest.raises(Exception, match=r"must be \(H, W\)"):
        rect.points_from_disparity(np.ones(3))


def test_T_world_rect_maps_rectified_points_to_the_same_world_points() -> None:
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], _ = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))
    T_world_cam[:3, 3] = [0.1, -0.05, 0.4]
    calib = make_rig(T_world_cam=T_world_cam)
    rect = compute_rectification(calib)
    X_left = scene_points(5)
    X_rect = X_left @ rect.R1.T
    hom = lambda X: np.hstack([X, np.ones((len(X), 1))])
    np.testing.assert_allclose(hom(X_rect) @ rect.T_world_rect.T, hom(X_left) @ T_world_cam.T, atol=1e-12)


def test_memoised_by_fingerprint_and_alpha() -> None:
    a = compute_rectification(make_rig(source="a.yaml"))
    assert compute_rectification(make_rig(source="a.yaml")) is a
    b = compute_rectification(make_rig(source="b.yaml"))
    assert b.source == "b.yaml" and b.map_left[0] is a.map_left[0]  # same numbers: maps are shared
    c = compute_rectification(make_rig(source="a.yaml"), alpha=1.0)
    assert c is not a and c.alpha == 1.0
    assert c.K_rect[0, 0] < a.K_rect[0, 0]  # alpha=1 keeps all raw pixels: wider view, shorter f
    assert not a.map_left[0].flags.writeable  # shared between callers, so read-only
    with pytest.raises(CalibrationError, match="alpha"):
        compute_rectification(make_rig(), alpha=2.0)


def test_maps_are_fixed_point(rig: StereoCalibration) -> None:
    rect = compute_rectification(rig)
    m1, m2 = rect.map_left
    assert m1.dtype == np.int16 and m1.shape == (HEIGHT, WIDTH, 2)
    assert m2.dtype == np.uint16 and m2.shape == (HEIGHT, WIDTH)


def test_swapped_eyes_and_vertical_rig_are_rejected() -> None:
    with pytest.raises(CalibrationError) as e:
        compute_rectification(make_rig(T=np.array([0.0045, 0.0, 0.0]), source="swapped.yaml"))
    assert "swapped.yaml: T" in str(e.value) and "swap" in str(e.value)
    with pytest.raises(CalibrationError) as e:
        compute_rectification(make_rig(T=np.array([0.0, -0.005, 0.0]), source="vertical.yaml"))
    assert "vertical.yaml: T" in str(e.value) and "vertical" in str(e.value)


def test_to_dict_is_json_serialisable_and_has_no_maps(rig: StereoCalibration) -> None:
    import json

    rect = compute_rectification(rig)
    d = json.loads(json.dumps(rect.to_dict()))
    assert "map_left" not in d and d["baseline_m"] == pytest.approx(rig.baseline_m)
    np.testing.assert_array_equal(np.array(d["Q"]), rect.Q)
    assert isinstance(rect, Rectification)


def test_ideal_rig_skips_the_remap_with_identical_output() -> None:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    ideal = compute_rectification(ideal_rig())
    assert ideal.is_identity
    out_l, out_r = ideal.rectify(left, right)
    # what cv2.remap would have given, and a copy (writing into it leaves the input alone)
    np.testing.assert_array_equal(out_l, cv2.remap(left, *ideal.map_left, interpolation=cv2.INTER_LINEAR))
    np.testing.assert_array_equal(out_r, right)
    out_l[:] = 0
    assert left.any()
    # a real rig (rotation, distortion) is remapped
    real = compute_rectification(make_rig())
    assert not real.is_identity
    assert not np.array_equal(real.rectify(left, right)[0], left)
