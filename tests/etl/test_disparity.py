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
    disp, valid = compute_disparity(left, right, SGBMConfig(num_disparities=64))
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
    # (the range check matches features on the whole of frame 0, so it rectifies that one frame whole)
    cfg = SGBMConfig(num_disparities=32, roi_margin_px=0, range_check=False)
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


def test_search_range_from_the_calibration_known_answers():
    from flowkit.etl.stages.disparity import disparity_range_px

    # dVRK endoscope (issue 13): fx = 1228 px, B = 4.1 mm; d = fx B / Z: 167.8 px at 30 mm, 25.2 px at 200 mm
    assert disparity_range_px(1228.0, 0.0041, (30.0, 200.0)) == (24, 160)  # 24 + 160 - 1 = 183 >= 169
    # the simulator at 640 px (hfov 60 deg: fx = 554.3 px, B = 5 mm): 92.4 px .. 13.9 px
    assert disparity_range_px(320 / np.tan(np.radians(30)), 0.005, (30.0, 200.0)) == (12, 96)
    # far away and tiny: never less than one block of 16
    assert disparity_range_px(100.0, 0.001, (500.0, 1000.0)) == (0, 16)
    with pytest.raises(ConfigError, match="baseline"):
        disparity_range_px(1228.0, 0.0, (30.0, 200.0))


def test_config_resolution_rules():
    auto = SGBMConfig()
    assert auto.num_disparities is None and auto.min_disparity is None
    r = auto.resolved(1228.0, 0.0041)
    assert (r.min_disparity, r.num_disparities) == (24, 160)
    # an explicit search range is kept; num alone keeps the old min 0
    assert SGBMConfig(num_disparities=64).resolved(1228.0, 0.0041).min_disparity == 0
    assert SGBMConfig(num_disparities=64, min_disparity=8).resolved(1.0, 1.0).num_disparities == 64
    # min alone: the span reaches the near end from that min (24 + 160 = 184 -> 184 - 0 -> 192)
    m = SGBMConfig(min_disparity=0).resolved(1228.0, 0.0041)
    assert (m.min_disparity, m.num_disparities) == (0, 192)
    with pytest.raises(ConfigError, match="search range is not set"):
        compute_disparity(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8), auto)
    with pytest.raises(ConfigError, match="working_distance_mm"):
        SGBMConfig(working_distance_mm=(200.0, 30.0))


class _Rect:
    def __init__(self, fx_px: float, baseline_m: float):
        self.K_rect = np.array([[fx_px, 0, 0], [0, fx_px, 0], [0, 0, 1]], float)
        self.baseline_m = baseline_m


class _Ctx:
    def __init__(self, fx_px: float, baseline_m: float):
        self.rect, self.episode = _Rect(fx_px, baseline_m), "ep"


def _run_stage(cfg: SGBMConfig, spec: SyntheticStereoSpec):
    (left, right), = render_frames(spec)
    stage = SGBMDisparityStage(cfg)
    (out,) = stage.process_frames(_Ctx(spec.fx_px, spec.baseline_m), {}, iter([{"left": left, "right": right}]))
    return out, stage.finalize(_Ctx(spec.fx_px, spec.baseline_m))[1]


def test_a_close_range_rig_beyond_64_disparities_is_covered_and_a_saturated_search_warns():
    """Issue 13: tissue at ~40 mm in front of a dVRK-like rig has disparities beyond 64 px. The old fixed 64
    saturated silently (depth wrong by ~50 %); the default range from the calibration covers it, and a range
    that is too short now warns and names the fix."""
    spec = SyntheticStereoSpec(width=320, height=64, num_frames=1, fx_px=600.0, baseline_m=0.005,
                               disparity_px=75.0, slope_u=0.0, seed=2)
    z_true_m = spec.fx_px * spec.baseline_m / spec.disparity_px  # 40 mm
    out, info = _run_stage(SGBMConfig(), spec)
    d = out["disparity_px"][:, 200:]
    assert np.isfinite(d).mean() > 0.8
    z = spec.fx_px * spec.baseline_m / np.nanmedian(d)
    assert abs(z - z_true_m) / z_true_m < 0.02
    assert info.warnings == []
    assert info.meta["num_disparities"] >= 96 and info.meta["near_edge_fraction"] < 0.01

    # the old fixed range: SGBM leaves most of it invalid (3.7 % valid, median 38 px here), never at the edge,
    # so only the sparse same-row feature matches of frame 0 can tell; the warning names the fix
    out64, info64 = _run_stage(SGBMConfig(num_disparities=64), spec)
    assert np.isfinite(out64["disparity_px"][:, 200:]).mean() < 0.2
    assert info64.meta["sparse_beyond_fraction"] > 0.9
    (w,) = info64.warnings
    assert "nearer than the disparity search covers (largest disparity 63 px" in w
    assert "lie beyond it, up to 75 px (40 mm)" in w and "--set disparity.num_disparities=96" in w
    # a working distance that is too far: the hint is a working distance that covers 75 px (40 mm)
    _, info_far = _run_stage(SGBMConfig(working_distance_mm=(60.0, 200.0)), spec)
    (w,) = info_far.warnings  # and no far-edge warning: the matches show the scene is near, not far
    assert "working_distance_mm=[31,200]" in w  # 3000 px mm / 31 mm = 97 px >= 1.25 x 75
    # without the feature check nothing warns: the check is what catches it
    _, info_off = _run_stage(SGBMConfig(num_disparities=64, range_check=False), spec)
    assert info_off.warnings == []


def test_pixels_at_the_edge_of_the_search_are_counted():
    from flowkit.etl.stages.disparity import edge_counts

    d = np.array([[np.nan, 14.0, 14.9, 20.0], [60.0, 61.0, 61.5, np.nan]], np.float32)
    # range 14 .. 14 + 48 - 1 = 61: near edge d >= 60, far edge d <= 15
    assert edge_counts(d, 14, 48).tolist() == [6, 3, 2]
