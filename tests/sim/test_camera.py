"""Camera geometry: K-exact projection, metric depth, stereo disparity consistency."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from flowkit.errors import ConfigError
from flowkit.sim.camera import (
    Lighting,
    StereoCameraConfig,
    StereoRig,
    projection_matrix_gl,
    render_depth_m,
    viewpoint_pose,
)


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _scene(cid):
    """A textured-free scene with depth variation along both image axes."""
    ball_c = np.array([0.012, 0.006, 0.004])
    ball = p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_SPHERE, radius=0.005, physicsClientId=cid),
                             basePosition=ball_c.tolist(), physicsClientId=cid)
    p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_BOX, halfExtents=[0.01, 0.01, 0.006], physicsClientId=cid),
                      basePosition=[-0.015, -0.005, 0.006], baseOrientation=p.getQuaternionFromEuler([0.3, 0.2, 0.7]),
                      physicsClientId=cid)
    p.createMultiBody(0, -1, p.createVisualShape(p.GEOM_BOX, halfExtents=[0.2, 0.2, 0.001], physicsClientId=cid),
                      basePosition=[0, 0, -0.001], physicsClientId=cid)
    return ball, ball_c


def test_rendered_sphere_centre_matches_K_projection(client):
    ball, c = _scene(client)
    rig = StereoRig(config=StereoCameraConfig(width=320, height=240),
                    T_world_cam=viewpoint_pose("similar", np.zeros(3)))
    view = rig.render(p, Lighting(), client_id=client)
    for seg, right in ((view.seg_left, False), (view.seg_right, True)):
        ys, xs = np.nonzero(seg == ball)
        uv, _ = rig.project(c, right=right)
        # A sphere's image centroid equals its centre's projection to well under a pixel at this size.
        assert abs(xs.mean() - uv[0]) < 0.3 and abs(ys.mean() - uv[1]) < 0.3


def test_depth_disparity_correspondence_sub_mm(client):
    """Left depth -> 3D -> right pixel at u - fx B / z, where the rendered right depth agrees sub-mm."""
    _scene(client)
    rig = StereoRig(config=StereoCameraConfig(width=320, height=240),
                    T_world_cam=viewpoint_pose("similar", np.zeros(3)))
    calib = rig.calibration()
    view = rig.render(p, Lighting(), client_id=client)
    fx, cx, cy = calib.K1[0, 0], calib.K1[0, 2], calib.K1[1, 2]
    B = calib.baseline_m
    assert np.allclose(calib.T, [-0.005, 0, 0]) and np.allclose(calib.R, np.eye(3))
    checked = 0
    for u, v in [(60, 80), (140, 120), (200, 150), (250, 60), (170, 95), (100, 170)]:
        z = float(view.depth_left_m[v, u])
        d = fx * B / z
        x_left = np.array([(u - cx) * z / fx, (v - cy) * z / fx, z])
        x_right = calib.R @ x_left + calib.T
        u_r = fx * x_right[0] / x_right[2] + cx
        assert abs(u_r - (u - d)) < 1e-6
        u0 = int(np.floor(u_r))
        a = u_r - u0
        zr = (1 - a) * view.depth_right_m[v, u0] + a * view.depth_right_m[v, u0 + 1]
        # Skip depth edges, where interpolating across a discontinuity is meaningless.
        if abs(view.depth_right_m[v, u0] - view.depth_right_m[v, u0 + 1]) > 0.002:
            continue
        assert abs(zr - x_right[2]) < 0.0005, (u, v, zr, x_right[2])
        checked += 1
    assert checked >= 4


def test_render_depth_m_known_answer():
    n, f = 0.01, 0.5
    z = np.array([0.02, 0.1, 0.3])
    buf = (1 / n - 1 / z) / (1 / n - 1 / f)  # OpenGL depth of a point at distance z
    assert np.allclose(render_depth_m(buf, n, f), z, rtol=1e-5)


def test_projection_matrix_uses_K():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    P = np.array(projection_matrix_gl(K, 320, 240, 0.01, 0.5)).reshape(4, 4).T
    assert P[0, 0] == pytest.approx(2 * 300 / 320) and P[1, 1] == pytest.approx(2 * 300 / 240)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="baseline_m"):
        StereoCameraConfig(baseline_m=5.0)
    with pytest.raises(ConfigError, match="viewpoint"):
        viewpoint_pose("nope", np.zeros(3))


def test_viewpoints_differ_and_jitter_is_seeded():
    a = viewpoint_pose("default", np.zeros(3), np.random.default_rng(3))
    b = viewpoint_pose("default", np.zeros(3), np.random.default_rng(3))
    e = viewpoint_pose("extreme", np.zeros(3))
    assert np.allclose(a, b)
    # The extreme view is lower (more grazing) than the default one.
    assert e[2, 3] < viewpoint_pose("default", np.zeros(3))[2, 3]


def test_rendered_depth_through_written_calibration_and_depth_stage_sub_mm(client, tmp_path):
    """Rendered left depth -> disparity with the calibration file the recorder writes -> flowkit's ``depth``
    stage reproduces the rendered depth (sub-millimetre), and rectification of the ideal rig is the identity."""
    from types import SimpleNamespace

    from flowkit.calib.loaders import load_calibration
    from flowkit.calib.rectify import compute_rectification
    from flowkit.etl.stages.depth import StereoDepthStage

    _scene(client)
    rig = StereoRig(config=StereoCameraConfig(width=160, height=120),
                    T_world_cam=viewpoint_pose("default", np.zeros(3), np.random.default_rng(5)))
    rig.calibration().save(tmp_path / "calibration.json")
    calib = load_calibration(tmp_path / "calibration.json")  # what `flowkit extract` reads
    rect = compute_rectification(calib)
    # Ideal rig (R = I, no distortion, K1 = K2): the rectified left camera is the raw left camera.
    assert np.allclose(rect.R1, np.eye(3), atol=1e-9) and np.allclose(rect.K_rect, rig.K, atol=1e-6)
    assert rect.baseline_m == pytest.approx(rig.config.baseline_m, rel=1e-9)
    assert np.allclose(rect.T_world_rect, rig.T_world_cam, atol=1e-9)
    depth = rig.render(p, Lighting(), client_id=client).depth_left_m
    seen = depth < 0.99 * rig.config.far_m
    assert seen.mean() > 0.9
    disparity = np.where(seen, rect.K_rect[0, 0] * rect.baseline_m / depth, 0.0).astype(np.float32)
    stage = StereoDepthStage()
    (out,) = stage.process_frames(SimpleNamespace(rect=rect), {}, iter([{"disparity.disparity_px": disparity}]))
    z = out["depth_m"]
    assert np.all(np.isnan(z[~seen]))
    err = np.abs(z[seen] - depth[seen])
    assert err.max() < 1e-4, err.max()  # 0.1 mm: float32 round trip only
