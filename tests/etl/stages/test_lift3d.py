"""lift3d on a synthetic plane of known depth: inverse projection, object frame, visibility."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import StageError
from flowkit.etl.stages.lift3d import Lift3dStereo, Lift3dStereoConfig

from .synth import BASELINE_M, FX, H, W, make_ctx

Z = 0.1  # metres: disparity fx * B / z = 80 * 0.005 / 0.1 = 4 px
D = FX * BASELINE_M / Z


def plane_inputs(T: int, tracks_uv: np.ndarray, visible: np.ndarray | None = None):
    disp = np.full((T, H, W), D, np.float32)
    depth = np.full((T, H, W), Z, np.float32)
    obj = np.zeros((T, H, W), np.uint8)
    obj[:, 20:30, 20:40] = 1  # centroid pixel (29.5, 24.5)
    tools = np.zeros((T, H, W), np.uint8)
    if visible is None:
        visible = np.all(np.isfinite(tracks_uv), axis=-1)
    return {
        "tracks2d": {"tracks_uv": tracks_uv.astype(np.float32), "visible": visible},
        "disparity": {"disparity_px": disp},
        "depth": {"depth_m": depth},
        "masks": {"object_mask": obj, "tool_mask": tools},
    }


def test_plane_known_depth_object_frame_with_rotated_world():
    # world = camera rotated 90 deg about z and shifted by (1, 2, 3) m
    T_wc = np.eye(4)
    T_wc[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T_wc[:3, 3] = [1.0, 2.0, 3.0]
    ctx = make_ctx(2, T_world_cam=T_wc)
    cx, cy = (W - 1) / 2, (H - 1) / 2  # 47.5, 35.5
    tracks = np.array([[[cx, cy], [cx + 8.0, cy]], [[cx + 0.5, cy + 0.25], [np.nan, np.nan]]])
    arrays, _out = Lift3dStereo().process(ctx, plane_inputs(2, tracks))
    # mask centroid in rect: ((29.5-47.5) z/fx, (24.5-35.5) z/fx, z) = (-0.0225, -0.01375, 0.1)
    c_rect = np.array([-0.0225, -0.01375, 0.1])
    R = T_wc[:3, :3]
    np.testing.assert_allclose(arrays["origin_world_m"], R @ c_rect + T_wc[:3, 3], atol=1e-9)
    q = arrays["queries_obj_m"].astype(np.float64)
    # principal point -> rect (0, 0, 0.1); object frame = R (p_rect - c_rect) = R (0.0225, 0.01375, 0)
    np.testing.assert_allclose(q[0, 0], [-0.01375, 0.0225, 0.0], atol=1e-7)
    # 8 px right -> x_rect = 8 * 0.1 / 80 = 0.01 -> + R (0.01, 0, 0) = (0, 0.01, 0)
    np.testing.assert_allclose(q[0, 1], [-0.01375, 0.0325, 0.0], atol=1e-7)
    # sub-pixel (0.5, 0.25) -> rect (0.000625, 0.0003125, 0.1)
    np.testing.assert_allclose(q[1, 0], R @ (np.array([0.000625, 0.0003125, 0.1]) - c_rect), atol=1e-7)
    np.testing.assert_array_equal(arrays["visibility"], [[True, True], [True, False]])
    assert np.all(np.isnan(q[1, 1]))
    assert arrays["queries_obj_m"].dtype == np.float32 and arrays["origin_world_m"].shape == (3,)


def test_visibility_needs_valid_and_consistent_depth():
    ctx = make_ctx(1)
    tracks = np.array([[[10.0, 10.0], [50.0, 50.0], [70.0, 20.0], [30.0, 60.0], [20.0, 40.0]]])
    inputs = plane_inputs(1, tracks)
    inputs["disparity"]["disparity_px"][0, 10, 10] = np.nan  # exactly on a hole: no valid neighbour weight
    inputs["depth"]["depth_m"][0, 10, 10] = np.nan
    # a 20 mm depth spike under query 1 that its window does not share
    inputs["disparity"]["disparity_px"][0, 50, 50] = FX * BASELINE_M / (Z - 0.02)
    inputs["depth"]["depth_m"][0, 50, 50] = Z - 0.02
    # query 2 sits in a mostly invalid window (only 5 of 25 pixels valid)
    win = inputs["depth"]["depth_m"][0, 18:23, 68:73]
    win[:] = np.nan
    win[2, :] = Z
    # query 3 was lost by the tracker; query 4 is a control on the clean plane
    visible = np.array([[True, True, True, False, True]])
    arrays, _ = Lift3dStereo(Lift3dStereoConfig(depth_tol_mm=5.0)).process(ctx, plane_inputs_with(inputs, visible))
    np.testing.assert_array_equal(arrays["visibility"][0], [False, False, False, False, True])
    # with a 25 mm tolerance the spike is accepted
    arrays, _ = Lift3dStereo(Lift3dStereoConfig(depth_tol_mm=25.0)).process(ctx, plane_inputs_with(inputs, visible))
    np.testing.assert_array_equal(arrays["visibility"][0], [False, True, False, False, True])
    assert arrays["queries_obj_m"][0, 1, 2] == pytest.approx(-0.02, abs=1e-6)  # 20 mm nearer than the plane


def plane_inputs_with(inputs, visible):
    out = dict(inputs)
    out["tracks2d"] = {**inputs["tracks2d"], "visible": visible}
    return out


def test_every_query_lost_is_a_stage_error_naming_the_episode():
    ctx = make_ctx(3, episode="ep_lost")
    tracks = np.full((3, 4, 2), np.nan)
    with pytest.raises(StageError, match=r"\[episode ep_lost\]\[stage lift3d\].*every query lost"):
        Lift3dStereo().process(ctx, plane_inputs(3, tracks))


def test_empty_initial_cloud_is_a_stage_error():
    ctx = make_ctx(1, episode="ep9")
    inputs = plane_inputs(1, np.array([[[40.0, 30.0]]]))
    inputs["depth"]["depth_m"][:] = np.nan
    with pytest.raises(StageError, match="ep9.*object frame"):
        Lift3dStereo().process(ctx, inputs)


def test_origin_leaves_out_frame0_depth_outliers_by_the_queries_rule():
    ctx = make_ctx(1)
    tracks = np.array([[[25.0, 25.0]]])
    inputs = plane_inputs(1, tracks)
    inputs["depth"]["depth_m"][0, 20:23, 36:40] = 0.35  # 12 of 200 object pixels: a patch of stereo outliers
    arrays, _ = Lift3dStereo().process(ctx, inputs)
    # the origin is the clean plane's centroid: mask pixels minus the patch, all at z = 0.1
    vs, us = np.nonzero(inputs["masks"]["object_mask"][0] & (inputs["depth"]["depth_m"][0] < 0.2))
    want = np.array([(us.mean() - 47.5) * Z / FX, (vs.mean() - 35.5) * Z / FX, Z])
    np.testing.assert_allclose(arrays["origin_world_m"], want, atol=1e-9)
    # with the band off the patch drags the origin ~15 mm back
    off, _ = Lift3dStereo(Lift3dStereoConfig(depth_outlier_mads=0)).process(ctx, inputs)
    assert off["origin_world_m"][2] > Z + 0.01


def test_queries_lost_to_the_end_are_warned_about_with_the_frame():
    from flowkit.etl.stages.lift3d import all_lost_from

    vis = np.ones((40, 3), bool)
    vis[30:] = False
    vis[10:14, :] = False  # an occlusion in the middle is no tail
    assert all_lost_from(vis) == 30
    vis[36:38, 0] = True
    assert all_lost_from(vis) is None  # 2 frames: too short to be more than an occlusion
    assert all_lost_from(np.zeros((5, 2), bool)) is None and all_lost_from(np.ones((5, 2), bool)) is None
    # Through the stage: tracks lost from frame 6 of 10 on.
    tracks = np.tile(np.array([[40.0, 25.0], [30.0, 22.0]]), (10, 1, 1))
    tracks[6:] = np.nan
    ctx = make_ctx(10, episode="ep_tail")
    arrays, out = Lift3dStereo().process(ctx, plane_inputs(10, tracks))
    assert not arrays["visibility"][6:].any() and arrays["visibility"][:6].all()
    assert out.meta["all_lost_from"] is None  # 4 frames < ALL_LOST_MIN_FRAMES
    tracks = np.tile(np.array([[40.0, 25.0], [30.0, 22.0]]), (12, 1, 1))
    tracks[6:] = np.nan
    arrays, out = Lift3dStereo().process(make_ctx(12, episode="ep_tail"), plane_inputs(12, tracks))
    assert out.meta["all_lost_from"] == 6
    assert any("ep_tail: every query is lost from frame 6 to the end (6 of 12" in w for w in out.warnings)
