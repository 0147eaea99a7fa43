"""tools: jaw closure with hysteresis, midpoint and 3D keypoints, and a never-visible tool."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt
from flowkit.etl.stages.tools import ToolsStereo, ToolsStereoConfig, jaw_closure

from .synth import BASELINE_M, FX, H, W, make_ctx

MM = 1e-3
Z = 0.1


def test_jaw_closure_hysteresis_and_hold_by_hand():
    d = np.array([8, 5, 3.9, 4.5, 5.2, np.nan, 3.0, np.nan, 4.9, 5.1]) * MM
    g = jaw_closure(d, d_closure_m=4 * MM, hysteresis_m=1 * MM)
    # open, open, close (<4), stay (4.5 <= 5), open (>5), hold open, close, hold, stay (4.9), open (5.1)
    np.testing.assert_array_equal(g, [0, 0, 1, 1, 0, 0, 1, 1, 1, 0])
    g0 = jaw_closure(d, d_closure_m=4 * MM, hysteresis_m=0.0)
    np.testing.assert_array_equal(g0, [0, 0, 1, 0, 0, 0, 1, 1, 0, 0])


def _inputs(kp_uv, kp_vis):
    T = kp_uv.shape[0]
    return {
        "tracks2d": {"tool_kp_uv": kp_uv.astype(np.float32), "tool_kp_visible": kp_vis},
        "disparity": {"disparity_px": np.full((T, H, W), FX * BASELINE_M / Z, np.float32)},
        "depth": {"depth_m": np.full((T, H, W), Z, np.float32)},
        "lift3d": {"origin_world_m": np.array([0.0, 0.0, Z])},
    }


def test_stage_midpoint_closure_and_never_visible_tool():
    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(
            ToolPrompt(name="psm1", jaw_tips=((40, 30), (48, 30)), jaw_base=(44, 20)),
            ToolPrompt(name="psm2", jaw_tips=((60, 30), (62, 30)), jaw_base=(61, 20)),
        ),
    )
    ctx = make_ctx(3, prompts=prompts, episode="ep3")
    T = 3
    kp = np.zeros((T, 2, 3, 2))
    # psm1: tips 8 px apart at t=0 (8 * 0.1 / 80 = 10 mm: open), 2 px (2.5 mm: closed) at t = 1, 2
    kp[:, 0] = [[40, 30], [48, 30], [44, 20]]
    kp[1:, 0, 1] = [42, 30]
    kp[:, 1] = np.nan  # psm2 is never tracked
    vis = np.zeros((T, 2, 3), bool)
    vis[:, 0] = True
    arrays, out = ToolsStereo(ToolsStereoConfig(d_closure_mm=4.0)).process(ctx, _inputs(kp, vis))
    np.testing.assert_allclose(arrays["jaw_opening_m"][:, 0], [10 * MM, 2.5 * MM, 2.5 * MM], rtol=1e-5)
    np.testing.assert_array_equal(arrays["jaw_closed"], [[0, 0], [1, 0], [1, 0]])
    np.testing.assert_array_equal(arrays["tool_visible"], [[1, 0], [1, 0], [1, 0]])
    # p^jaw at t = 0 (grasp centre): halfway between the base (44, 20) and the tips' midpoint (44, 30), pixel
    # (44, 25) -> rect ((44-47.5)/800, (25-35.5)/800, 0.1) minus origin
    np.testing.assert_allclose(arrays["jaw_midpoint_obj_m"][0, 0], [-3.5 / 800, -10.5 / 800, 0.0], atol=1e-7)
    tips_cfg = ToolsStereoConfig(d_closure_mm=4.0, midpoint="tips")
    arrays_tips, _ = ToolsStereo(tips_cfg).process(ctx, _inputs(kp, vis))
    np.testing.assert_allclose(arrays_tips["jaw_midpoint_obj_m"][0, 0], [-3.5 / 800, -5.5 / 800, 0.0], atol=1e-7)
    assert arrays["jaw_points_obj_m"].shape == (3, 2, 3, 3)
    assert np.all(np.isnan(arrays["jaw_midpoint_obj_m"][:, 1]))
    assert len(out.warnings) == 1 and "ep3" in out.warnings[0] and "'psm2'" in out.warnings[0]


def test_tool_mask_depth_pools_the_tools_pixels_and_tips_share_depth():
    """A thin jaw whose own pixels have no depth takes the tool's depth around it, not the tissue's."""
    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=((40, 30), (48, 30)), jaw_base=(44, 20)),),
    )
    ctx = make_ctx(1, prompts=prompts)
    kp = np.array([[[[40, 30], [48, 30], [44, 20]]]], np.float64)
    vis = np.ones((1, 1, 3), bool)
    inputs = _inputs(kp, vis)
    depth = np.full((1, H, W), 0.2, np.float32)  # tissue behind, 200 mm
    tool = np.zeros((1, H, W), np.uint8)
    tool[0, 14:27, 38:51] = 1  # clevis around the base at 100 mm, 120 mm near tip 2, none at tip 1
    depth[0, 14:27, 38:51] = Z
    tool[0, 28:33, 45:51] = 1
    depth[0, 28:33, 45:51] = 0.12
    depth[0, 28:33, 38:43] = np.nan
    inputs["depth"] = {"depth_m": depth}
    inputs["masks"] = {"tool_mask": tool}
    # jaw_length_mm=0: the tool-mask depths as they are (the rigid-bar constraint is tested below)
    arrays, _ = ToolsStereo(ToolsStereoConfig(base_depth_offset_mm=0.0, jaw_length_mm=0.0)).process(ctx, inputs)
    p = arrays["jaw_points_obj_m"][0, 0].astype(np.float64) + np.array([0.0, 0.0, Z])
    # tip 1 has no tool depth within 6 px, so the doubled window pools the clevis (0.1, not the tissue's
    # 0.2); tip 2 has 0.12; both take the mean 0.11; base 0.1
    np.testing.assert_allclose(p[:, 2], [0.11, 0.11, Z], atol=1e-6)
    np.testing.assert_allclose(arrays["jaw_opening_m"][0, 0], 8 * 0.11 / 80, rtol=1e-5)
    # the pivot lies behind the clevis surface: base + 3 mm (the tips keep their own depths)
    offset, _ = ToolsStereo(ToolsStereoConfig(base_depth_offset_mm=3.0, jaw_length_mm=0.0)).process(ctx, inputs)
    p = offset["jaw_points_obj_m"][0, 0].astype(np.float64) + np.array([0.0, 0.0, Z])
    np.testing.assert_allclose(p[:, 2], [0.11, 0.11, 0.103], atol=1e-6)
    point, _ = ToolsStereo(ToolsStereoConfig(depth_source="point")).process(ctx, inputs)
    assert not np.isfinite(point["jaw_points_obj_m"][0, 0, 0]).any()  # the tip's own pixel has no depth


def _rigid_bar_scene(tips_depth_m: float):
    """One tool: base pixel (44, 20) on a mask patch at depth Z, tips (40|48, 30) on a patch reading
    ``tips_depth_m``; the true tips' midpoint lies at 0.105 m on its ray. Returns (ctx, inputs, ray, base, L):
    ``ray(u, v)`` the unit-depth ray, ``base`` the base's 3D point, ``L`` the true base-to-tips distance."""
    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=((40, 30), (48, 30)), jaw_base=(44, 20)),),
    )
    ctx = make_ctx(1, prompts=prompts)
    kp = np.array([[[[40, 30], [48, 30], [44, 20]]]], np.float64)
    inputs = _inputs(kp, np.ones((1, 1, 3), bool))
    depth = np.full((1, H, W), 0.2, np.float32)
    tool = np.zeros((1, H, W), np.uint8)
    tool[0, 14:27, 38:51] = 1
    depth[0, 14:27, 38:51] = Z
    tool[0, 28:33, 38:51] = 1
    depth[0, 28:33, 38:51] = tips_depth_m
    inputs["depth"] = {"depth_m": depth}
    inputs["masks"] = {"tool_mask": tool}
    K = ctx.rect.K_rect

    def ray(u, v):
        return np.linalg.solve(K, [u, v, 1.0])

    base, mid = Z * ray(44, 20), 0.105 * ray(44, 30)
    return ctx, inputs, ray, base, float(np.linalg.norm(mid - base))


def test_rigid_bar_constraint_puts_the_tips_one_jaw_length_from_the_base():
    """The tips' mask depth is off (0.11 m); the jaw-length constraint recovers the true 0.105 m."""
    ctx, inputs, _, _, L = _rigid_bar_scene(0.11)  # base at 100 mm, the tips' pixels read 110 mm
    K = ctx.rect.K_rect
    cfg = ToolsStereoConfig(base_depth_offset_mm=0.0, jaw_length_mm=1000 * L, tip_extent_mm=0.0)
    arrays, _ = ToolsStereo(cfg).process(ctx, inputs)
    p = arrays["jaw_points_obj_m"][0, 0].astype(np.float64) + np.array([0.0, 0.0, Z])
    np.testing.assert_allclose(p[:, 2], [0.105, 0.105, Z], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(p[:2].mean(axis=0) - p[2]), L, rtol=1e-5)
    np.testing.assert_allclose(arrays["jaw_opening_m"][0, 0], 8 * 0.105 / K[0, 0], rtol=1e-5)


def test_jaw_direction_away_takes_the_solution_behind_the_base():
    """Tips' mask depth reads in front of the base (98 mm): ``mask_depth`` follows it onto the front solution
    of the rigid-bar constraint, ``away`` (default) keeps the true one behind the base (105 mm)."""
    ctx, inputs, ray, base, L = _rigid_bar_scene(0.098)
    r = ray(44, 30)  # |z r - base| = L: z^2 (r.r) - 2 z (r.base) + |base|^2 - L^2 = 0
    z_front = min(np.roots([r @ r, -2 * r @ base, base @ base - L * L]))
    assert z_front < Z - 1e-3
    tip_z = {}
    for direction in ("away", "mask_depth"):
        cfg = ToolsStereoConfig(base_depth_offset_mm=0.0, jaw_length_mm=1000 * L, tip_extent_mm=0.0, jaw_direction=direction)
        arrays, _ = ToolsStereo(cfg).process(ctx, inputs)
        tip_z[direction] = float(arrays["jaw_points_obj_m"][0, 0, 0, 2]) + Z
    assert tip_z["away"] == pytest.approx(0.105, abs=1e-6)
    assert tip_z["mask_depth"] == pytest.approx(z_front, abs=1e-6)
    with pytest.raises(ConfigError, match="jaw_direction"):
        ToolsStereoConfig(jaw_direction="towards")


def test_tip_extent_moves_the_tips_back_along_the_bar():
    """The tip pixel is the silhouette's end, ``e`` beyond the tip point: the rigid bar is solved for
    ``L + e`` (the pixel's ray at 0.105 m) and the tips put back to ``L`` on the base-tip line."""
    ctx, inputs, ray, base, L_pix = _rigid_bar_scene(0.11)  # base-to-pixel-point distance L_pix
    e = 0.002
    cfg = ToolsStereoConfig(base_depth_offset_mm=0.0, jaw_length_mm=1000 * (L_pix - e), tip_extent_mm=1000 * e)
    arrays, _ = ToolsStereo(cfg).process(ctx, inputs)
    p = arrays["jaw_points_obj_m"][0, 0].astype(np.float64) + np.array([0.0, 0.0, Z])
    end = 0.105 * ray(44, 30)
    expect = base + (end - base) * (L_pix - e) / L_pix
    np.testing.assert_allclose(p[:2].mean(axis=0), expect, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(p[:2].mean(axis=0) - p[2]), L_pix - e, rtol=1e-5)
    with pytest.raises(ConfigError, match="tip_extent_mm"):
        ToolsStereoConfig(tip_extent_mm=-1.0)


def test_mask_coverage_in_meta_and_a_warning_when_low():
    from flowkit.etl.stages.tools import tool_mask_coverage

    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=((40, 30), (48, 30)), jaw_base=(44, 20)),
               ToolPrompt(name="psm2", jaw_tips=((70, 30), (72, 30)), jaw_base=(71, 20))),
    )
    T = 4
    kp = np.zeros((T, 2, 3, 2))
    kp[:, 0] = [[40, 30], [48, 30], [44, 20]]
    kp[:, 1] = [[70, 30], [72, 30], [71, 20]]
    kp[3, 1] = np.nan  # psm2 lost in the last frame
    vis = np.isfinite(kp).all(axis=-1)
    tool_mask = np.zeros((T, H, W), np.uint8)
    tool_mask[:, 18:32, 40:49] |= 1  # psm1's mask on its jaw in every frame
    tool_mask[0, 18:32, 69:74] |= 2  # psm2's mask only at frame 0 ...
    tool_mask[1:3, 50:60, 10:20] |= 2  # ... then on something far from its jaw (a vessel loop)
    np.testing.assert_array_equal(tool_mask_coverage(tool_mask, kp, radius_px=6),
                                  [[1, 1], [1, 0], [1, 0], [1, 0]])
    inputs = {**_inputs(kp, vis), "masks": {"tool_mask": tool_mask}}
    _, out = ToolsStereo(ToolsStereoConfig()).process(make_ctx(T, prompts=prompts, episode="epC"), inputs)
    assert out.meta["mask_coverage"] == [1.0, 0.25]
    low = [w for w in out.warnings if "mask near its tracked jaw keypoints" in w]
    assert len(low) == 1 and "epC" in low[0] and "'psm2'" in low[0] and "25 %" in low[0]
    with pytest.raises(ConfigError, match="min_mask_coverage"):
        ToolsStereoConfig(min_mask_coverage=1.5)

