"""queries: farthest point sampling in the eroded frame-0 object mask, with valid depth only."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError, StageError
from flowkit.etl.stages.lift3d import valid_object_depth
from flowkit.etl.stages.queries import QueriesFps, QueriesFpsConfig

from .synth import H, W, make_ctx

Z = 0.1


def _inputs(mask: np.ndarray, depth: np.ndarray | None = None, tools: np.ndarray | None = None):
    d = np.full((1, H, W), Z, np.float32) if depth is None else depth[None]
    masks = {"object_mask": mask[None].astype(np.uint8)}
    if tools is not None:
        masks["tool_mask"] = tools[None].astype(np.uint8)
    return {"masks": masks, "depth": {"depth_m": d}}


def test_fps_in_a_rectangle_known_answer():
    mask = np.zeros((H, W), bool)
    mask[10:31, 20:61] = True  # u in [20, 60], v in [10, 30]; eroded by 2: u in [22, 58], v in [12, 28]
    cfg = QueriesFpsConfig(num_queries=3, erode_px=2, space="image")
    arrays, out = QueriesFps(cfg).process(make_ctx(1), _inputs(mask))
    uv = arrays["queries_uv"]
    assert uv.shape == (3, 2) and uv.dtype == np.float32
    # the pixel nearest the centroid (40, 20); then the four corners of the eroded rectangle tie (d^2 =
    # 18^2 + 8^2) and the first in row-major order wins, (22, 12); then (58, 12) and (58, 28) tie at
    # min distance sqrt(388) to the chosen two, and (58, 12) comes first
    assert uv.tolist() == [[40.0, 20.0], [22.0, 12.0], [58.0, 12.0]]
    # 3D from frame-0 depth in the rectified camera frame: (u - cx) z / fx
    np.testing.assert_allclose(arrays["queries_rect_m"][0], [(40 - 47.5) * Z / 80, (20 - 35.5) * Z / 80, Z], rtol=1e-6)
    assert out.warnings == []


def test_only_valid_depth_and_fewer_than_k_warns():
    mask = np.zeros((H, W), bool)
    mask[10:20, 10:20] = True  # eroded by 2: u, v in [12, 17]
    depth = np.full((H, W), np.nan, np.float32)
    depth[14:16, 14:17] = Z  # 6 valid pixels inside the eroded mask
    depth[10, 10] = Z  # valid but eroded away
    arrays, out = QueriesFps(QueriesFpsConfig(num_queries=64)).process(make_ctx(1, episode="epQ"), _inputs(mask, depth))
    assert {tuple(p) for p in arrays["queries_uv"].tolist()} == {(14, 14), (15, 14), (16, 14), (14, 15), (15, 15), (16, 15)}
    assert len(out.warnings) == 1 and "epQ" in out.warnings[0] and "only 6" in out.warnings[0]


def test_queries_keep_off_the_tools_by_the_erosion_radius():
    mask = np.zeros((H, W), bool)
    mask[10:30, 10:30] = True
    tools = np.zeros((H, W), bool)
    tools[:, 10:15] = True  # a tool over the left quarter of the object
    arrays, _ = QueriesFps(QueriesFpsConfig(num_queries=16, erode_px=2)).process(make_ctx(1), _inputs(mask, tools=tools))
    assert arrays["queries_uv"][:, 0].min() == 17  # first object column 15, eroded by 2


def test_no_valid_pixel_is_a_stage_error_naming_the_episode():
    mask = np.zeros((H, W), bool)
    mask[10:20, 10:20] = True
    with pytest.raises(StageError, match=r"\[episode epZ\]\[stage queries\].*no frame-0 object pixel with valid depth"):
        QueriesFps().process(make_ctx(1, episode="epZ"), _inputs(mask, np.full((H, W), np.nan, np.float32)))


def test_config_validation():
    with pytest.raises(ConfigError, match="num_queries.*0"):
        QueriesFpsConfig(num_queries=0)
    with pytest.raises(ConfigError, match="space"):
        QueriesFpsConfig(space="uv")


def _outlier_patch_scene():
    """A 40 x 30 px object at 109 mm with a 10 x 10 px patch of stereo outliers at 286-394 mm (a patch is
    self-consistent, so a local window test keeps it)."""
    mask = np.zeros((H, W), bool)
    mask[15:45, 20:60] = True
    _, uu = np.mgrid[0:H, 0:W]
    depth = (0.109 + 0.0002 * (uu - 40)).astype(np.float32)  # gently slanted surface, 105-113 mm
    patch = np.zeros((H, W), bool)
    patch[18:28, 45:55] = True
    rng = np.random.default_rng(0)
    depth[patch] = rng.uniform(0.286, 0.394, int(patch.sum()))
    return mask, depth, patch


def test_no_query_lands_on_a_patch_of_depth_outliers():
    mask, depth, patch = _outlier_patch_scene()
    # before: FPS in 3D goes straight for the far-away patch
    off = QueriesFps(QueriesFpsConfig(num_queries=64, depth_outlier_mads=0)).process(make_ctx(1), _inputs(mask, depth))[0]
    uv_off = off["queries_uv"].astype(int)
    assert patch[uv_off[:, 1], uv_off[:, 0]].sum() >= 5
    arrays, out = QueriesFps(QueriesFpsConfig(num_queries=64)).process(make_ctx(1, episode="epO"), _inputs(mask, depth))
    uv = arrays["queries_uv"].astype(int)
    assert uv.shape == (64, 2)
    assert not patch[uv[:, 1], uv[:, 0]].any()
    assert arrays["queries_rect_m"][:, 2].max() < 0.115
    assert out.meta["depth_outliers"] == 100
    assert any("epO" in w and "100 frame-0 object pixels" in w and "depth_outlier_mads" in w for w in out.warnings)


def test_queries_and_lift3d_share_one_rule_of_valid_depth():
    """The object frame's origin leaves out the same outlier pixels the queries do (one function)."""
    from flowkit.etl.stages.lift3d import initial_object_origin, valid_object_depth
    from flowkit.geometry.frames import backproject

    mask, depth, patch = _outlier_patch_scene()
    rule = valid_object_depth(depth, mask)
    np.testing.assert_array_equal(rule.valid, mask & ~patch)
    ctx = make_ctx(1)
    origin = initial_object_origin(ctx, mask, None, depth)
    vs, us = np.nonzero(mask & ~patch)
    want = backproject(np.stack([us, vs], 1).astype(np.float64), depth[vs, us].astype(np.float64), ctx.rect.K_rect).mean(0)
    np.testing.assert_allclose(origin, want, atol=1e-9)  # T_world_rect is the identity here
    assert 0.105 < origin[2] < 0.113


def test_outlier_band_keeps_a_steep_but_clean_surface():
    mask = np.zeros((H, W), bool)
    mask[5:65, 5:90] = True
    _, uu = np.mgrid[0:H, 0:W]
    depth = (0.04 + 0.04 * (uu - 5) / 85).astype(np.float32)  # 40-80 mm across the object
    assert valid_object_depth(depth, mask).num_outliers == 0


def test_outlier_fields_are_validated():
    with pytest.raises(ConfigError, match="depth_outlier_mads"):
        QueriesFpsConfig(depth_outlier_mads=-1)
    with pytest.raises(ConfigError, match="depth_outlier_min_mm"):
        QueriesFpsConfig(depth_outlier_min_mm=0)
