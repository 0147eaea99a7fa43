"""The SGBM disparity stage: known answers on synthetic pairs and on real Middlebury data."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.etl.stages.depth import depth_from_disparity, points_from_depth
from flowkit.etl.stages.disparity import SGBMConfig, SGBMDisparityStage, component_boxes, compute_disparity
from flowkit.testing.synthetic import SyntheticStereoSpec, disparity_field, render_frames

# Measured with benchmarks/bench_stereo.py (docs/benchmarks.md): 6.1 % bad pixels (|err| > 2 px) among
# valid pixels with ground truth, 86.5 % of ground-truth pixels valid. Guards sit a little above/below.
MOTORCYCLE_BAD_RATE_MAX = 0.07
MOTORCYCLE_DENSITY_MIN = 0.84


def test_motorcycle_bad_pixel_rate():
    skdata = pytest.importorskip("skimage.data")
    left, right, gt = skdata.stereo_motorcycle()
    disp, valid = compute_disparity(left, right, SGBMConfig())
    has_gt = np.isfinite(gt)
    err = np.abs(disp - gt)
    bad = np.mean(err[has_gt & valid] > 2.0)
    density = np.mean(valid[has_gt])
    assert bad <= MOTORCYCLE_BAD_RATE_MAX, f"bad-pixel rate {bad:.4f}"
    assert density >= MOTORCYCLE_DENSITY_MIN, f"density {density:.4f}"


def test_sub_pixel_disparity_on_a_slanted_plane():
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=1, fx_px=140.0, disparity_px=12.3, slope_u=0.015)
    (left, right), = render_frames(spec)
    disp, valid = compute_disparity(left, right, SGBMConfig(num_disparities=32))
    gt = disparity_field(spec)
    region = valid[:, 40:]
    assert region.mean() > 0.8
    err = np.abs(disp - gt)[:, 40:][region]
    assert np.median(err) < 0.25  # sub-pixel, not integer disparities
    assert np.mean(np.abs(disp[valid] - np.round(disp[valid])) > 0.01) > 0.3


def test_roi_restricts_matching_and_matches_full_frame_inside():
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=1, fx_px=140.0)
    (left, right), = render_frames(spec)
    cfg = SGBMConfig(num_disparities=32)
    full, _ = compute_disparity(left, right, cfg)
    roi = (70, 30, 140, 90)
    part, valid = compute_disparity(left, right, cfg, roi=roi)
    assert not valid[:30].any() and not valid[:, :70].any() and not valid[90:].any()
    inside = np.isfinite(full[30:90, 70:140]) & np.isfinite(part[30:90, 70:140])
    assert inside.mean() > 0.8
    assert np.median(np.abs(full[30:90, 70:140][inside] - part[30:90, 70:140][inside])) < 0.1


def test_component_boxes_split_far_masks_and_merge_near_ones():
    obj = np.zeros((120, 160), np.uint8)
    obj[50:60, 100:110] = 1
    tools = np.zeros((120, 160), np.uint8)
    tools[0:20, 0:20] = 1  # tool 0 far up-left: its own box
    tools[55:65, 112:120] = 2  # tool 1 touching the object: merged with it
    boxes = component_boxes(obj, tools, margin=4, pad_left=10)
    assert sorted(boxes) == [(0, 0, 24, 24), (96, 46, 124, 69)]
    assert component_boxes(np.zeros_like(obj), np.zeros_like(tools), 4) == []


def test_stage_matches_only_the_mask_components():
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=1, fx_px=140.0)
    (left, right), = render_frames(spec)
    cfg = SGBMConfig(num_disparities=32, roi_margin_px=0)
    full, _ = compute_disparity(left, right, cfg)
    obj = np.zeros((120, 160), np.uint8)
    obj[70:100, 120:150] = 1
    tools = np.zeros((120, 160), np.uint8)
    tools[10:30, 60:80] = 1
    roi = np.array([60, 10, 150, 100], np.int32)  # the masks stage's single box around both
    frame = {"left": left, "right": right, "masks.object_mask": obj, "masks.tool_mask": tools, "masks.roi": roi}
    (out,) = SGBMDisparityStage(cfg).process_frames(None, {}, iter([frame]))
    valid = out["valid"]
    assert valid[70:100, 120:150].mean() > 0.8 and valid[10:30, 60:80].mean() > 0.5
    # between the two components nothing was matched, although the single roi covers it
    assert not valid[40:60, 60:110].any() and valid.sum() <= 30 * 30 + 20 * 20
    both = valid & np.isfinite(full)
    assert np.median(np.abs(out["disparity_px"][both] - full[both])) < 0.1
    (box,) = SGBMDisparityStage(SGBMConfig(num_disparities=32, roi_margin_px=0, roi_mode="box")).process_frames(
        None, {}, iter([frame]))
    assert box["valid"][40:60, 80:110].mean() > 0.8


def test_explicit_left_right_check_only_removes_pixels():
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=1, fx_px=140.0)
    (left, right), = render_frames(spec)
    a, va = compute_disparity(left, right, SGBMConfig(num_disparities=32))
    b, vb = compute_disparity(left, right, SGBMConfig(num_disparities=32, lr_check_px=1.0))
    assert not (vb & ~va).any()
    assert vb.mean() > 0.5 * va.mean()


def test_depth_known_answer_and_points():
    d = np.array([[10.0, 0.0], [np.nan, 20.0]], np.float32)
    z = depth_from_disparity(d, 500.0, 0.005)
    assert z[0, 0] == pytest.approx(0.25) and z[1, 1] == pytest.approx(0.125)
    assert np.isnan(z[0, 1]) and np.isnan(z[1, 0])
    K = np.array([[500.0, 0, 1.0], [0, 500.0, 0.0], [0, 0, 1]])
    p = points_from_depth(np.full((2, 2), 0.5, np.float32), K)
    assert p[0, 0] == pytest.approx([(-1.0) / 500 * 0.5, 0.0, 0.5])
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert points_from_depth(np.full((2, 2), 0.5, np.float32), K, T)[1, 1] == pytest.approx([1.0, 2.0 + 0.5 / 500, 3.5])


def test_bad_sgbm_config():
    with pytest.raises(ConfigError, match="num_disparities"):
        SGBMConfig(num_disparities=20)
    with pytest.raises(ConfigError, match="p2"):
        SGBMConfig(p1=100, p2=50)
    with pytest.raises(ConfigError, match="mode"):
        SGBMConfig(mode="fast")


def test_right_crops_on_demand_give_the_same_disparity():
    """The runner rectifies only the matched crops of the right image (``right_region``)."""
    import cv2

    from flowkit.etl.runner import _FrameItem, _RightEye

    spec = SyntheticStereoSpec(width=160, height=120, num_frames=1, fx_px=140.0)
    (left, right), = render_frames(spec)
    # A non-trivial remap of a "raw" right image stands in for the rectification maps.
    h, w = right.shape[:2]
    mx, my = np.meshgrid(np.arange(w, dtype=np.float32) * 0.98 + 1.3, np.arange(h, dtype=np.float32) * 1.01 - 0.4)
    maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    eye = _RightEye(right, maps)
    rectified = eye.full()
    np.testing.assert_array_equal(eye.region(30, 20, 90, 70), rectified[20:70, 30:90])
    cfg = SGBMConfig(num_disparities=32, roi_margin_px=0)
    obj = np.zeros((120, 160), np.uint8)
    obj[70:100, 120:150] = 1
    tools = np.zeros((120, 160), np.uint8)
    tools[10:30, 60:80] = 1
    masks = {"masks.object_mask": obj, "masks.tool_mask": tools}
    (want,) = SGBMDisparityStage(cfg).process_frames(None, {}, iter([{"left": left, "right": rectified, **masks}]))
    item = _FrameItem(eye)
    item.update({"left": left, **masks})
    (got,) = SGBMDisparityStage(cfg).process_frames(None, {}, iter([item]))
    assert "right" not in dict.keys(item)  # never rectified as a whole
    np.testing.assert_array_equal(got["disparity_px"], want["disparity_px"])
    assert want["valid"].any()
    full_fn, _ = compute_disparity(left, lambda x0, y0, x1, y1: rectified[y0:y1, x0:x1], cfg, roi=(40, 10, 150, 100))
    full_arr, _ = compute_disparity(left, rectified, cfg, roi=(40, 10, 150, 100))
    np.testing.assert_array_equal(full_fn, full_arr)


def test_depth_from_disparity_edge_values():
    d = np.array([[0.0, -2.0, np.nan, np.inf, 1e-30, 8.0, 200.0, 2.5]], np.float32)
    z = depth_from_disparity(d, 100.0, 0.01, min_depth_m=0.01, max_depth_m=0.45)
    assert np.all(np.isnan(z[0, :5]))  # zero, negative, NaN, inf (z = 0 < min) and tiny (z = inf) disparities
    assert z.dtype == np.float32 and z[0, 5] == np.float32(1.0) / np.float32(8.0)
    assert np.isnan(z[0, 6])  # 0.005 m: nearer than min_depth_m
    assert z[0, 7] == np.float32(1.0) / np.float32(2.5)  # 0.4 m: inside the range


def test_a_box_at_the_left_border_narrower_than_the_search_range_is_matched_not_crashed():
    """A tiny needle box at x < num_disparities made SGBM allocate a negative size (OpenCV -4)."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    cfg = SGBMConfig(num_disparities=64)
    disp, valid = compute_disparity(left, right, cfg, roi=(2, 40, 14, 60))
    assert disp.shape == (120, 160) and not np.isfinite(disp[:, 20:]).any()
    # An image narrower than the search range: the box is left unmatched, never an error.
    disp, valid = compute_disparity(np.ascontiguousarray(left[:, :40]), np.ascontiguousarray(right[:, :40]), cfg, roi=(0, 0, 30, 30))
    assert not valid.any()
