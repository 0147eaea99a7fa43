"""Calibrations made before a crop or at another resolution: known-answer geometry and the size hints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flowkit.calib import StereoCalibration, adapt_calibration, compute_rectification, fit_calibration
from flowkit.calib.adapt import calibration_size_before, check_crop_and_scale, parse_crop
from flowkit.errors import CalibrationError, ConfigError

from .rigs import full_frame_rig, ideal_rig, project, scene_points

_ITER = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def triangulate(calib: StereoCalibration, uv_l: np.ndarray, uv_r: np.ndarray) -> tuple[np.ndarray, float]:
    """3D points (n, 3) in the rectified left frame, metres, from raw pixel matches, with flowkit's
    rectification and ``points_from_disparity``; and the largest row difference after rectification, px."""
    rect = compute_rectification(calib)
    rl = cv2.undistortPointsIter(uv_l.reshape(-1, 1, 2), calib.K1, calib.D1, rect.R1, rect.P1, _ITER).reshape(-1, 2)
    rr = cv2.undistortPointsIter(uv_r.reshape(-1, 1, 2), calib.K2, calib.D2, rect.R2, rect.P2, _ITER).reshape(-1, 2)
    return rect.points_from_disparity(rl[:, 0] - rr[:, 0], uv=rl), float(np.max(np.abs(rl[:, 1] - rr[:, 1])))


def test_cropped_calibration_triangulates_the_same_points() -> None:
    full = full_frame_rig()
    x0, y0, w, h = 100, 64, 1040, 896
    crop = full.cropped(x0, y0, w, h)
    assert crop.image_size == (w, h)
    assert crop.K1[0, 2] == pytest.approx(633.4 - x0) and crop.K2[1, 2] == pytest.approx(507.1 - y0)
    assert crop.K1[0, 0] == full.K1[0, 0] and np.array_equal(crop.D1, full.D1) and np.array_equal(crop.T, full.T)

    X_left = scene_points(80, seed=1) * 0.6  # 24-90 mm: the endoscope's working distance
    uv_l, uv_r = project(full, X_left)
    inside = np.all((uv_l >= (x0, y0)) & (uv_l < (x0 + w, y0 + h)), axis=1)
    inside &= np.all((uv_r >= (x0, y0)) & (uv_r < (x0 + w, y0 + h)), axis=1)
    assert inside.sum() >= 40
    X_left, uv_l, uv_r = X_left[inside], uv_l[inside], uv_r[inside]

    pts_full, dy_full = triangulate(full, uv_l, uv_r)
    pts_crop, dy_crop = triangulate(crop, uv_l - (x0, y0), uv_r - (x0, y0))  # the same pixels, in the crop
    X_rect = X_left @ compute_rectification(full).R1.T  # x_rect = R1 @ x_left
    assert dy_full < 0.01 and dy_crop < 0.01  # both rectify the matches onto one row
    np.testing.assert_allclose(pts_full, X_rect, atol=1e-7)
    np.testing.assert_allclose(pts_crop, X_rect, atol=1e-7)
    # The uncropped calibration on the cropped pixels is off by millimetres: the crop matters.
    pts_wrong, _ = triangulate(full, uv_l - (x0, y0), uv_r - (x0, y0))
    assert np.max(np.linalg.norm(pts_wrong - X_rect, axis=1)) > 2e-3


def test_scaled_calibration_triangulates_the_same_points_and_depth_for_scaled_disparity() -> None:
    full = full_frame_rig()
    half = full.scaled_by(0.5)
    assert half.image_size == (640, 512)
    X_left = scene_points(40, seed=2) * 0.6
    uv_l, uv_r = project(full, X_left)

    def to_half(uv: np.ndarray) -> np.ndarray:
        return (uv + 0.5) * 0.5 - 0.5  # cv2.resize's pixel-centre mapping

    pts_full, _ = triangulate(full, uv_l, uv_r)
    pts_half, dy = triangulate(half, to_half(uv_l), to_half(uv_r))
    assert dy < 0.01
    np.testing.assert_allclose(pts_half, pts_full, atol=1e-7)

    ideal = ideal_rig(f=500.0, baseline_m=0.005)
    r_full, r_half = compute_rectification(ideal), compute_rectification(ideal.scaled_by(0.5))
    disparity_px = np.array([5.0, 12.5, 31.0, 80.0])
    np.testing.assert_allclose(r_half.depth_from_disparity(disparity_px * 0.5), r_full.depth_from_disparity(disparity_px),
                               rtol=1e-12)
    np.testing.assert_allclose(r_full.depth_from_disparity(disparity_px), 500.0 * 0.005 / disparity_px, rtol=1e-12)


def test_crop_then_scale_known_intrinsics() -> None:
    full = full_frame_rig()
    got = adapt_calibration(full, crop_px=(0, 32, 1280, 960), scale=0.5)
    assert got.image_size == (640, 480)
    assert got.K1[0, 0] == pytest.approx(1228.0 * 0.5)
    assert got.K1[0, 2] == pytest.approx((633.4 + 0.5) * 0.5 - 0.5)
    assert got.K1[1, 2] == pytest.approx((519.8 - 32 + 0.5) * 0.5 - 0.5)
    assert got.K2[1, 2] == pytest.approx((507.1 - 32 + 0.5) * 0.5 - 0.5)
    assert adapt_calibration(full) is full
    assert calibration_size_before((640, 480), scale=0.5) == (1280, 960)
    assert calibration_size_before((640, 480), crop_px=(0, 32, 1280, 960), scale=0.5) == (1280, 992)


def test_fit_calibration_hints_the_flags_that_fit() -> None:
    full = full_frame_rig(source="dvrk.yaml")
    with pytest.raises(CalibrationError) as e:
        fit_calibration(full, (640, 512), what="episode ep0 left image")
    msg = str(e.value)
    assert msg.startswith("episode ep0 left image is 640x512 but calibration says 1280x1024 (dvrk.yaml: image_size)")
    assert "the calibration is 1280x1024, the video 640x512: if the video was resized after calibration, pass " \
        "--calibration-scale 0.5" in msg
    assert fit_calibration(full, (640, 512), scale=0.5).image_size == (640, 512)
    # With flags that do not fit, the error names them, what they give, and the flags that would fit.
    with pytest.raises(CalibrationError) as e:
        fit_calibration(full, (640, 480), scale=0.5, what="left video")
    msg = str(e.value)
    assert "left video is 640x480 but the 1280x1024 calibration with --calibration-scale 0.5 is 640x512" in msg
    assert "--calibration-crop X,Y,1280,960 --calibration-scale 0.5" in msg and "(0,32 if it was centred)" in msg
    assert fit_calibration(full, (640, 480), crop_px=(0, 32, 1280, 960), scale=0.5).image_size == (640, 480)
    assert fit_calibration(full, (1280, 1024)) is full


def test_bad_crops_and_scales_are_named() -> None:
    full = full_frame_rig(source="dvrk.yaml")
    with pytest.raises(CalibrationError, match=r"crop 0,100,1280,960 .* not inside the calibrated 1280x1024 image "
                                               r"\(dvrk.yaml: calibration_crop\)"):
        full.cropped(0, 100, 1280, 960)
    with pytest.raises(CalibrationError, match="calibration_crop"):
        full.cropped(0.5, 0, 640, 480)
    with pytest.raises(CalibrationError, match="calibration_scale"):
        full.scaled_by(0.0)
    assert parse_crop(" 0, 32,1280,960") == (0, 32, 1280, 960)
    for bad in ("0,32,1280", "a,b,c,d", "-1,0,10,10", "0,0,0,10"):
        with pytest.raises(ConfigError, match="--calibration-crop"):
            parse_crop(bad)
    with pytest.raises(ConfigError, match="calibration_scale"):
        check_crop_and_scale(None, -2.0)
    with pytest.raises(ConfigError, match="calibration_crop"):
        check_crop_and_scale((0, 0, 10.5, 10), None)  # type: ignore[arg-type]
