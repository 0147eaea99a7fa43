"""A smoothly moving simulated endoscope: the motion itself, the rendered frames that follow it and the true
poses in gt/; off by default, where recordings are unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.sim.camera import CameraMotion


def test_motion_starts_at_the_frame0_pose_and_stays_within_its_amplitude():
    m = CameraMotion(translation_mm=4.0, rotation_deg=3.0, period_s=4.0)
    np.testing.assert_allclose(m.T_cam0_camt(0.0), np.eye(4), atol=1e-15)
    ts = np.linspace(0, 8, 161)
    T = np.stack([m.T_cam0_camt(t) for t in ts])
    assert np.allclose(np.einsum("nij,nkj->nik", T[:, :3, :3], T[:, :3, :3]), np.eye(3))  # rotations
    trans_mm = 1000 * np.linalg.norm(T[:, :3, 3], axis=1)
    angle_deg = np.degrees(np.arccos(np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 4.0 < trans_mm.max() < 4.0 * np.sqrt(1 + 1 + 0.09) and 3.0 < angle_deg.max() < 3.0 * np.sqrt(2)
    # smooth: at most amplitude * 2 pi / period * |(1, 0.5, 0.3)| = 7.3 mm/s, 0.36 mm per 50 ms step
    assert np.abs(np.diff(trans_mm)).max() < 0.37
    np.testing.assert_allclose(T[-1], np.eye(4), atol=1e-12)  # periodic
    assert CameraMotion.parse("off") is None and CameraMotion.parse("2,1,6") == CameraMotion(
        translation_mm=2, rotation_deg=1, period_s=6)
    with pytest.raises(ConfigError, match="MM,DEG"):
        CameraMotion.parse("fast")


def test_a_moving_endoscope_renders_from_its_pose_and_writes_it_to_gt(tmp_path, tiny_camera):
    from flowkit.sim.episode import EpisodeConfig, run_episode
    from flowkit.sim.record import write_episode

    motion = CameraMotion(translation_mm=6.0, rotation_deg=4.0, period_s=1.0)
    still = run_episode(EpisodeConfig(task="needle_pickup", camera=tiny_camera, max_frames=3, fps=4.0))
    moved = run_episode(EpisodeConfig(task="needle_pickup", camera=tiny_camera, max_frames=3, fps=4.0,
                                      camera_motion=motion))
    assert still.camera_pose_world is None
    P = moved.camera_pose_world
    assert P.shape == (3, 4, 4)
    np.testing.assert_allclose(P[0], moved.rig.T_world_cam)  # calibration.json stays frame 0's camera
    np.testing.assert_allclose(P[1], moved.rig.T_world_cam @ motion.T_cam0_camt(0.25))
    np.testing.assert_array_equal(moved.rgb_left[0], still.rgb_left[0])
    assert not np.array_equal(moved.rgb_left[1], still.rgb_left[1])
    # the moving frames' depth is the depth seen from the moved camera: a true surface point projects onto
    # pixels whose depth matches its own with the per-frame pose, not with the frame-0 one
    from dataclasses import replace

    for t in (1, 2):
        rig_t = replace(moved.rig, T_world_cam=P[t])
        vis = moved.track_visible[t]
        uv, z = rig_t.project(moved.tracks_world_m[t][vis].astype(np.float64))
        ui, vi = np.round(uv).astype(int).T
        assert np.median(np.abs(moved.depth_left_m[t][vi, ui] - z)) < 1e-3
    write_episode(moved, tmp_path / "moved")
    write_episode(still, tmp_path / "still")
    np.testing.assert_allclose(np.load(tmp_path / "moved" / "gt" / "camera_pose_world.npy"), P)
    assert not (tmp_path / "still" / "gt" / "camera_pose_world.npy").exists()
