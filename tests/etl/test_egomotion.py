"""Stage ``egomotion`` (a moving endoscope): PnP on synthetic points, the recorded-pose CSV, and a simulated
recording with a moving endoscope against its true camera poses, where lift3d's queries of the still needle
stay still with the stage and drift without it."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flowkit.errors import InputError
from flowkit.etl.stages.egomotion import (
    EgomotionRecorded,
    EgomotionRecordedConfig,
    invert_pose,
    pose_error,
    pose_from_points,
    project,
    read_camera_poses_csv,
)

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _pose(rotvec_deg, t_mm) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = np.asarray(t_mm, float) * 1e-3
    return T


def test_pose_from_points_recovers_a_known_pose_despite_outliers():
    rng = np.random.default_rng(0)
    # a bumpy tissue surface 80-120 mm in front of the frame-0 camera
    uv0 = rng.uniform([10, 10], [310, 230], size=(200, 2))
    z = 0.1 + 0.02 * rng.uniform(-1, 1, size=200)
    X = np.linalg.solve(K, np.vstack([uv0.T, np.ones(200)])).T * z[:, None]
    T_true = _pose([1.0, -2.5, 0.7], [3.0, -1.5, 2.0])
    uv, depth = project(X, T_true, K)
    assert np.all(depth > 0)
    uv = uv + rng.normal(0, 0.2, uv.shape)
    uv[:30] += rng.uniform(5, 20, size=(30, 2))  # 15 % gross outliers (a tool tracked as background)
    est = pose_from_points(X, uv, K, reprojection_px=1.0)
    assert est is not None
    rot_deg, trans_mm = pose_error(est.T_cam0_camt, T_true)
    assert rot_deg < 0.05 and trans_mm < 0.2
    assert not est.inliers[:30].any() and est.inliers[30:].mean() > 0.95
    assert pose_from_points(X[:5], uv[:5], K) is None  # too few points for a pose


def test_recorded_poses_from_a_quaternion_csv_with_times(tmp_path: Path):
    # the left camera's pose in a robot base frame at 10 Hz; the recording is at 20 fps
    T_base = _pose([10, 20, 30], [50, 60, 70])
    poses = [T_base @ _pose([0, 2.0 * k, 0], [1.0 * k, 0, 0]) for k in range(4)]
    lines = ["t_s,x,y,z,qx,qy,qz,qw"]
    for k, T in enumerate(poses):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        lines.append(",".join(str(v) for v in [0.1 * k, *(T[:3, 3] * 1e3), *q]))
    path = tmp_path / "camera_poses.csv"
    path.write_text("\n".join(lines) + "\n")
    T_ref_cam = read_camera_poses_csv(path, 7, 20.0, position_unit="mm")
    assert T_ref_cam.shape == (7, 4, 4)
    np.testing.assert_allclose(T_ref_cam[2], poses[1], atol=1e-9)
    # halfway between two poses: half the pan and half the translation
    rel = invert_pose(T_ref_cam[0]) @ T_ref_cam[3]
    rot_deg, trans_mm = pose_error(rel, _pose([0, 3.0, 0], [1.5, 0, 0]))
    assert rot_deg < 1e-4 and trans_mm < 1e-6

    ctx = SimpleNamespace(episode="ep", num_frames=7, fps=20.0, recording_dir=tmp_path,
                          rect=SimpleNamespace(R1=np.eye(3)))
    arrays, out = EgomotionRecorded(EgomotionRecordedConfig(position_unit="mm")).process(ctx, {})
    T = arrays["T_cam0_camt_m"]
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    rot_deg, trans_mm = pose_error(T[6], _pose([0, 6.0, 0], [3.0, 0, 0]))
    assert rot_deg < 1e-4 and trans_mm < 1e-6
    assert arrays["valid"].all() and out.meta["path"] == str(path)


def test_recorded_poses_csv_matrix_rows_and_errors(tmp_path: Path):
    header = "frame," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4))
    T1 = _pose([0, 0, 5], [2, 0, 0])
    path = tmp_path / "p.csv"
    path.write_text(f"{header}\n1,{','.join(map(str, T1.ravel()))}\n0,{','.join(map(str, np.eye(4).ravel()))}\n")
    T = read_camera_poses_csv(path, 2, 30.0)
    np.testing.assert_allclose(T[1], T1)
    with pytest.raises(InputError, match="every frame 0..2"):
        read_camera_poses_csv(path, 3, 30.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(InputError, match=r"bad\.csv: needs columns m00..m33"):
        read_camera_poses_csv(bad, 1, 30.0)
    # a relative path needs the recording's folder; an absolute template names the episode
    ctx = SimpleNamespace(episode="p", num_frames=2, fps=30.0, rect=SimpleNamespace(R1=np.eye(3)))
    arrays, _ = EgomotionRecorded(EgomotionRecordedConfig(path=str(tmp_path / "{episode}.csv"))).process(ctx, {})
    np.testing.assert_allclose(arrays["T_cam0_camt_m"][1], T1)


# ------------------------------------------------------------------------------ simulated moving endoscope

EP = "needle_pickup_dvrk_00000"
FRAMES = 20


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    """A 160x120, 20-frame needle_pickup recording with a moving endoscope (4 mm, 3 deg, period 4 s; the
    needle lies still), extracted up to lift3d with and without the egomotion stage."""
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.sim.camera import CameraMotion
    from flowkit.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("ego")
    record(RecordConfig(task="needle_pickup", episodes=1, out=root / "videos", resolution=(160, 120),
                        max_frames=FRAMES, camera_motion=CameraMotion(translation_mm=4, rotation_deg=3, period_s=4)))
    caches = {}
    # the same disparity settings both ways (egomotion needs the background's depth: use_roi false)
    for name, pipeline, overrides in (("ego", "moving_camera", ()), ("still", "default", ("disparity.use_roi=false",))):
        caches[name] = root / f"cache_{name}"
        rep = extract(ExtractOptions(input=root / "videos", out=root / f"ds_{name}", cache=caches[name],
                                     pipeline=pipeline, overrides=overrides, until="lift3d", threads=1))
        assert rep.ok, [e.error for e in rep.episodes]
    return root, caches


def _load(cache: Path, stage: str, name: str) -> np.ndarray:
    from flowkit.etl.cache import load_array

    return np.asarray(load_array(cache / "episodes" / EP / stage / name))


def test_egomotion_against_the_true_camera_poses(moving):
    """Measured at 160x120 (fx 139 px, disparities 4-8 px, 26-65 background inliers): rotation error median
    0.32 deg, max 0.88 deg; translation error median 0.93 mm, max 2.6 mm, while the camera turns up to
    3.46 deg and moves up to 4.76 mm. The bounds leave about 1.5x of that (RANSAC on few corners, SGBM at
    4-8 px of disparity); at 320x240 (40 frames) it is 0.12 / 0.41 deg and 0.37 / 0.92 mm."""
    root, caches = moving
    T = _load(caches["ego"], "egomotion", "T_cam0_camt_m")
    valid = _load(caches["ego"], "egomotion", "valid")
    gt = np.load(root / "videos" / EP / "gt" / "camera_pose_world.npy")
    assert T.shape == gt.shape == (FRAMES, 4, 4) and T.dtype == np.float64
    true = np.stack([invert_pose(gt[0]) @ g for g in gt])  # the left camera at t in the camera at frame 0
    err = np.array([pose_error(a, b) for a, b in zip(T, true)])
    moved = np.array([pose_error(np.eye(4), b) for b in true])
    assert valid.all()
    assert np.median(moved[:, 0]) > 2.5 and np.median(moved[:, 1]) > 3.0  # without the stage: the whole motion
    assert np.median(err[:, 0]) < 0.5 and err[:, 0].max() < 1.4
    assert np.median(err[:, 1]) < 1.4 and err[:, 1].max() < 4.0


def test_lifted_queries_of_a_still_object_stay_still_with_egomotion(moving):
    """The needle does not move (gt), so its lifted queries should not. Their drift from frame 0 across the
    frame-0 camera's image plane (the camera pans and shifts sideways; the depth axis holds the 160x120
    stereo noise, 1 px of disparity is ~30 mm there), median over the second half of the frames: measured
    10.2 mm without the stage (the camera's motion) and 3.7 mm with it."""
    import json

    root, caches = moving
    gt = np.load(root / "videos" / EP / "gt" / "tracks_world_m.npy")
    assert np.abs(gt - gt[0]).max() < 1e-4  # the needle lies still
    R_world_cam0 = np.array(json.loads((root / "videos" / EP / "calibration.json").read_text())["T_world_cam"])[:3, :3]

    def drift_mm(cache: Path) -> float:
        q = _load(cache, "lift3d", "queries_obj_m")
        v = _load(cache, "lift3d", "visibility")
        d_cam0 = (q - q[0]) @ R_world_cam0  # object frame has the world's axes -> frame-0 camera axes
        d = 1000.0 * np.linalg.norm(d_cam0[..., :2], axis=2)
        d[~(v & v[0])] = np.nan
        return float(np.nanmedian(d[FRAMES // 2:]))

    with_ego, without = drift_mm(caches["ego"]), drift_mm(caches["still"])
    assert without > 7.0
    assert with_ego < 0.5 * without


def test_schema_lists_the_outputs_of_both_impls_and_the_default_pipeline_does_not_read_it():
    import json

    from flowkit.etl.pipeline import load_pipeline
    from flowkit.etl.registry import get_stage

    schema = json.loads((Path(__file__).resolve().parents[2] / "schemas" / "stages" / "egomotion.schema.json").read_text())
    assert schema["x-flowkit-impls"] == ["pnp", "recorded"]
    for impl in schema["x-flowkit-impls"]:
        assert tuple(get_stage("egomotion", impl).outputs) == tuple(schema["x-flowkit-arrays"])
    # optional everywhere: pipelines without the stage read the same inputs (and keep their cache keys)
    for stage, impl in (("lift3d", "stereo"), ("tools", "stereo"), ("pointclouds", "masked_depth")):
        assert "egomotion" in get_stage(stage, impl).optional_inputs
    assert "egomotion" not in load_pipeline("default").stage_names
    moving = load_pipeline("moving_camera").stage_names
    assert moving.index("depth") < moving.index("egomotion") < moving.index("lift3d")


def test_pointclouds_lift_frame_t_through_the_camera_motion():
    from flowkit.etl.stages.pointclouds import PointcloudsMaskedDepth, PointcloudsMaskedDepthConfig

    H, W = 24, 32
    mask = np.zeros((2, H, W), np.uint8)
    mask[:, 6:18, 8:24] = 1
    inputs = {"masks": {"object_mask": mask, "tool_mask": np.zeros_like(mask)},
              "depth": {"depth_m": np.full((2, H, W), 0.1, np.float32)},
              "lift3d": {"origin_world_m": np.zeros(3)}}
    T_move = np.stack([np.eye(4), _pose([0, 0, 0], [10.0, 0, 0])])  # frame 1: the camera 10 mm to the right
    ctx = SimpleNamespace(episode="ep", rect=SimpleNamespace(K_rect=np.array([[40.0, 0, 16], [0, 40, 12], [0, 0, 1]]),
                                                            T_world_rect=np.eye(4)))
    cfg = PointcloudsMaskedDepthConfig(num_points=64)

    def centroids(extra: dict) -> np.ndarray:
        out = list(PointcloudsMaskedDepth(cfg).process_frames(ctx, {**inputs, **extra}, iter([{}, {}])))
        return np.stack([o["points_obj_m"][: int(o["count"])].mean(axis=0) for o in out])

    still, moved = centroids({}), centroids({"egomotion": {"T_cam0_camt_m": T_move}})
    np.testing.assert_allclose(still[1], still[0], atol=1e-6)  # the same pixels: the same points
    # ... seen from 10 mm to the right: 10 mm to the right in the frame-0 camera (to the 1 mm voxels and FPS)
    np.testing.assert_allclose(moved[1] - moved[0], [0.01, 0, 0], atol=1.5e-3)


def test_a_pose_csv_next_to_the_recording_is_found_and_keys_the_cache(tmp_path: Path):
    """egomotion: recorded finds camera_poses.csv beside the recording (the runner's ctx.recording_dir), and the
    CSV's content is part of the stage's cache key: unchanged -> cached, edited -> recomputed."""
    from flowkit.etl.cache import load_array
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    ep = write_frame_dir_episode(tmp_path / "in" / "ep", SyntheticStereoSpec(width=96, height=72, num_frames=3))
    (ep / "camera_poses.csv").write_text("frame,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,1\n1,1,0,0,0,0,0,1\n2,2,0,0,0,0,0,1\n")
    pipe = tmp_path / "recorded.yaml"
    pipe.write_text("name: recorded\nstages:\n  rectify: {impl: opencv, config: {}}\n"
                    "  egomotion: {impl: recorded, config: {position_unit: mm}}\n")
    opts = ExtractOptions(pipeline=pipe, input=tmp_path / "in", out=tmp_path / "ds", workers=1)

    def run():
        r = extract(opts)
        (e,) = r.episodes
        assert e.ok, e.error
        status = {s.stage: s.status for s in e.stages}["egomotion"]
        T = np.asarray(load_array(r.cache_dir / "episodes" / "ep" / "egomotion" / "T_cam0_camt_m"))
        return status, T

    status, T = run()
    assert status == "computed"
    np.testing.assert_allclose(T[2, :3, 3], [0.002, 0, 0], atol=1e-12)  # 2 mm along the rectified x
    assert run()[0] == "cached"
    (ep / "camera_poses.csv").write_text("frame,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,1\n1,1,0,0,0,0,0,1\n2,5,0,0,0,0,0,1\n")
    status, T = run()
    assert status == "computed"
    np.testing.assert_allclose(T[2, :3, 3], [0.005, 0, 0], atol=1e-12)
