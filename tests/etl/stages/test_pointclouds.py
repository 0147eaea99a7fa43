"""pointclouds: masked depth -> outlier removal -> voxels -> exactly N points in the object frame."""

from __future__ import annotations

import numpy as np

from flowkit.etl.stages.pointclouds import (
    PointcloudsMaskedDepth,
    PointcloudsMaskedDepthConfig,
    resample_exact,
)

from .synth import H, W, make_ctx

Z = 0.1


def test_resample_exact_repeats_and_counts():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    rows, n = resample_exact(pts, 5)
    assert n == 3
    np.testing.assert_array_equal(rows[:, 0], [0, 1, 2, 0, 1])
    rows, n = resample_exact(pts, 2)
    assert n == 2 and rows.shape == (2, 3)
    rows, n = resample_exact(np.zeros((0, 3)), 4)
    assert n == 0 and np.all(np.isnan(rows))


def _run(cfg, obj, tools, depth, episode="ep0"):
    T = obj.shape[0]
    ctx = make_ctx(T, episode=episode)
    stage = PointcloudsMaskedDepth(cfg)
    frames = [{"masks.object_mask": obj[t], "masks.tool_mask": tools[t], "depth.depth_m": depth[t]} for t in range(T)]
    inputs = {"lift3d": {"origin_world_m": np.array([0.0, 0.0, Z])}}
    out = list(stage.process_frames(ctx, inputs, iter(frames)))
    return out, stage.finalize(ctx)[1]


def test_plane_patch_tool_removed_outlier_removed_and_empty_frame():
    T = 2
    obj = np.zeros((T, H, W), np.uint8)
    obj[0, 20:40, 20:50] = 1  # 600 pixels at z = 0.1: 1.25 mm pixel pitch
    tools = np.zeros((T, H, W), np.uint8)
    tools[0, 20:40, 40:50] = 1  # the right third is a tool
    depth = np.full((T, H, W), Z, np.float32)
    depth[0, 30, 25] = 0.05  # a 50 mm flyer
    cfg = PointcloudsMaskedDepthConfig(num_points=512, voxel_mm=0.5, tool_margin_px=0)
    out, meta = _run(cfg, obj, tools, depth, episode="epP")
    p = out[0]["points_obj_m"]
    assert p.shape == (512, 3) and p.dtype == np.float32
    # 20 x 20 pixels remain, minus the flyer; voxels (0.5 mm) are finer than the pixel pitch
    assert int(out[0]["count"]) == 399
    # object frame: origin at (0, 0, 0.1) -> the plane is z = 0; the flyer is gone
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-6)
    # u in [20, 39] only (the tool columns 40..49 are removed): x = (u - 47.5) * 0.1 / 80
    assert p[:, 0].max() <= (39 - 47.5) * Z / 80 + 1e-6
    assert int(out[1]["count"]) == 0 and np.all(np.isnan(out[1]["points_obj_m"]))
    assert any("epP" in w and "frames 1" in w for w in meta.warnings)


def test_downsampling_to_exactly_n_spreads_points():
    obj = np.zeros((1, H, W), np.uint8)
    obj[0, 10:60, 10:80] = 1
    depth = np.full((1, H, W), Z, np.float32)
    out, _ = _run(PointcloudsMaskedDepthConfig(num_points=64), obj, np.zeros_like(obj), depth)
    p = out[0]["points_obj_m"]
    assert int(out[0]["count"]) == 64 and len({tuple(r) for r in p.tolist()}) == 64
    # FPS reaches the extent of the patch: x spans ~ (10..79 - 47.5) * 0.1 / 80
    assert p[:, 0].min() < (12 - 47.5) * Z / 80 and p[:, 0].max() > (77 - 47.5) * Z / 80


def test_large_masks_are_bounded_by_max_voxels_and_still_give_exactly_n():
    obj = np.zeros((1, H, W), np.uint8)
    obj[0, 2:70, 2:94] = 1  # 6256 pixels, each its own 0.1 mm voxel
    depth = np.full((1, H, W), Z, np.float32)
    cfg = PointcloudsMaskedDepthConfig(num_points=256, voxel_mm=0.1, max_voxels=1000, outlier_neighbors=8)
    grid = np.stack(np.meshgrid(np.arange(92) * 1.25e-3, np.arange(68) * 1.25e-3, [0.0]), -1).reshape(-1, 3)
    assert 256 <= len(PointcloudsMaskedDepth(cfg)._clean(grid)) <= 1000  # the voxel grid was coarsened
    out, _ = _run(cfg, obj, np.zeros_like(obj), depth)
    p = out[0]["points_obj_m"]
    assert int(out[0]["count"]) == 256 and len({tuple(r) for r in p.tolist()}) == 256
    assert p[:, 0].min() < (6 - 47.5) * Z / 80 and p[:, 0].max() > (89 - 47.5) * Z / 80


def test_max_voxels_below_num_points_is_a_config_error():
    import pytest

    from flowkit.errors import ConfigError

    with pytest.raises(ConfigError, match="max_voxels"):
        PointcloudsMaskedDepthConfig(num_points=1024, max_voxels=100)


def test_pixels_to_object_is_backprojection_then_the_transform():
    from flowkit.etl.stages.pointclouds import _pixels_to_object
    from flowkit.geometry.frames import backproject, transform_points

    rng = np.random.default_rng(1)
    us, vs = rng.integers(0, W, 200), rng.integers(0, H, 200)
    z = rng.uniform(0.05, 0.2, 200)
    K = np.array([[80.0, 0.3, 47.5], [0, 82.0, 35.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T[:3, 3] = [0.01, -0.02, 0.3]
    p_cam = backproject(np.stack([us, vs], axis=1).astype(np.float64), z, K)
    got = _pixels_to_object(us, vs, z, K, T)
    np.testing.assert_allclose(got, transform_points(T, p_cam), rtol=0, atol=1e-15)
    # bit for bit the arithmetic the stage used before (backproject, then T column by column)
    want = np.stack([p_cam[:, 0] * T[i, 0] + p_cam[:, 1] * T[i, 1] + p_cam[:, 2] * T[i, 2] + T[i, 3]
                     for i in range(3)], axis=1)
    np.testing.assert_array_equal(got, want)


def _plane_with_detached_clump(gap_z_m: float = 0.03):
    """A 1 mm grid on a 48 x 40 mm plane (1920 points) and a 28-point clump ``gap_z_m`` behind it."""
    g = np.stack(np.meshgrid(np.arange(48) * 1e-3, np.arange(40) * 1e-3, [0.0]), -1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    clump = np.array([0.02, 0.02, gap_z_m]) + rng.uniform(-1.5e-3, 1.5e-3, (28, 3))
    return g, clump


def test_detached_outlier_clump_is_removed_by_dbscan():
    plane, clump = _plane_with_detached_clump()
    pts = np.concatenate([plane, clump])
    # the statistical test alone keeps the clump: its points are each other's neighbours
    off = PointcloudsMaskedDepth(PointcloudsMaskedDepthConfig(voxel_mm=0.0, cluster_eps_mm=0.0))._clean(pts)
    assert (off[:, 2] > 0.02).sum() >= 20
    got = PointcloudsMaskedDepth(PointcloudsMaskedDepthConfig(voxel_mm=0.0))._clean(pts)
    assert (got[:, 2] > 0.005).sum() == 0
    # every plane point the statistical test kept is still there
    assert len(got) == int((off[:, 2] < 0.005).sum()) > 0.85 * len(plane)


def test_dbscan_keeps_an_object_cut_in_two_by_a_tool():
    plane, _ = _plane_with_detached_clump()
    halves = plane[(plane[:, 0] < 0.015) | (plane[:, 0] > 0.024)]  # an 8 mm gap where a tool crosses
    cfg = PointcloudsMaskedDepthConfig(voxel_mm=0.0)
    got = PointcloudsMaskedDepth(cfg)._clean(halves)
    stat_only = PointcloudsMaskedDepth(cfg.replace(cluster_eps_mm=0.0))._clean(halves)
    assert len(got) == len(stat_only) and got[:, 0].min() < 0.002 and got[:, 0].max() > 0.045


def test_detached_clump_in_the_depth_map_leaves_the_stage_cloud():
    obj = np.zeros((1, H, W), np.uint8)
    obj[0, 10:60, 10:80] = 1
    depth = np.full((1, H, W), Z, np.float32)
    depth[0, 28:40, 40:52] = Z - 0.03  # a 12 x 12 px patch of stereo outliers 30 mm in front of the surface
    cfg = PointcloudsMaskedDepthConfig(num_points=256)
    out, _ = _run(cfg, obj, np.zeros_like(obj), depth)
    p = out[0]["points_obj_m"]
    assert int(out[0]["count"]) == 256
    assert np.abs(p[:, 2]).max() < 1e-6  # all on the plane z = 0 (origin at the plane's depth)
    out_off, _ = _run(cfg.replace(cluster_eps_mm=0.0), obj, np.zeros_like(obj), depth)
    assert (out_off[0]["points_obj_m"][:, 2] < -0.02).any()  # the statistical test alone keeps it


def test_cluster_fields_are_validated():
    import pytest

    from flowkit.errors import ConfigError

    with pytest.raises(ConfigError, match="cluster_eps_mm"):
        PointcloudsMaskedDepthConfig(cluster_eps_mm=-1.0)
    with pytest.raises(ConfigError, match="cluster_min_points"):
        PointcloudsMaskedDepthConfig(cluster_min_points=0)
