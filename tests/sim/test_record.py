"""record(): one tiny episode on disk, every file with the documented shapes; prompts inside the image."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowkit.calib.stereo import StereoCalibration
from flowkit.errors import ConfigError
from flowkit.sim.record import RecordConfig, record


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("videos")
    cfg = RecordConfig(task="needle_handover", robot="dvrk", episodes=1, out=out, seed=7,
                       resolution=(160, 120), max_frames=4)
    return cfg, record(cfg)


def test_record_writes_every_file_with_shapes(recorded):
    _cfg, results = recorded
    assert len(results) == 1
    r = results[0]
    ep = r.path
    assert ep.name == "needle_handover_dvrk_00007"
    for name in ("left.mp4", "right.mp4", "calibration.json", "meta.json", "prompts.json"):
        assert (ep / name).stat().st_size > 0, name
    meta = json.loads((ep / "meta.json").read_text())
    assert meta["task_name"] == "needle_handover" and meta["seed"] == 7 and meta["num_frames"] == 4
    assert isinstance(meta["task"], str) and len(meta["task"]) > 20
    T, H, W = 4, 120, 160
    gt = ep / "gt"
    tracks = np.load(gt / "tracks_world_m.npy")
    M = tracks.shape[1]
    assert tracks.shape == (T, M, 3) and M > 10
    assert np.load(gt / "track_visible.npy").shape == (T, M)
    assert np.load(gt / "contact.npy").shape == (T, M, 2)
    assert np.load(gt / "jaw_closed.npy").shape == (T, 2)
    assert np.load(gt / "jaw_points_world_m.npy").shape == (T, 2, 3, 3)
    assert np.load(gt / "ee_pose_world.npy").shape == (T, 2, 4, 4)
    assert np.load(gt / "robot_joints.npy").shape == (T, 2, 7)
    assert np.load(gt / "jaw_angle_rad.npy").shape == (T, 2)
    masks = np.load(gt / "masks.npz")
    assert masks["masks_object"].shape == (T, H, W) and masks["masks_object"].dtype == np.uint8
    assert masks["masks_tools"].shape == (T, H, W) and set(np.unique(masks["masks_tools"])) <= {0, 1, 2}
    assert masks["depth_left_m"].dtype == np.float16
    outcome = json.loads((gt / "outcome.json").read_text())
    assert set(outcome) >= {"success", "reason", "grasp_point_world_m"}


def test_calibration_round_trips(recorded):
    _, results = recorded
    d = json.loads((results[0].path / "calibration.json").read_text())
    calib = StereoCalibration.from_dict(d, source="calibration.json")
    assert calib.image_size == (160, 120)
    assert calib.baseline_m == pytest.approx(0.005)


def test_prompts_lie_on_the_object_in_frame_0(recorded):
    _, results = recorded
    ep = results[0].path
    prompts = json.loads((ep / "prompts.json").read_text())
    assert prompts["format"] == "flowkit.prompts" and prompts["version"] == 1 and prompts["frame"] == 0
    mask0 = np.load(ep / "gt" / "masks.npz")["masks_object"][0]
    pts = prompts["object"]["points"]
    assert len(pts) >= 3
    for u, v in pts:
        assert mask0[v, u] == 1
    u0, v0, u1, v1 = prompts["object"]["box"]
    assert 0 <= u0 <= u1 < 160 and 0 <= v0 <= v1 < 120
    names = [t["name"] for t in prompts["tools"]]
    assert names == ["psm1", "psm2"]
    for t in prompts["tools"]:
        for u, v in t["jaw_tips"] + [t["jaw_base"]]:
            assert 0 <= u <= 159 and 0 <= v <= 119


def test_video_frames_match_resolution(recorded):
    import av

    _, results = recorded
    with av.open(str(results[0].path / "left.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 4 and frames[0].shape == (120, 160, 3)


def test_record_config_errors_name_the_option():
    with pytest.raises(ConfigError, match="--workers"):
        RecordConfig(task="needle_pickup", workers=0)
    with pytest.raises(ConfigError, match="--resolution"):
        RecordConfig(task="needle_pickup", resolution=(161, 120))


def test_record_mcap_has_image_and_camera_info_topics(tmp_path):
    from flowkit.io.mcap import list_topics

    res = record(RecordConfig(task="needle_pickup", episodes=1, out=tmp_path, resolution=(160, 120), max_frames=2,
                              format="mcap"))
    topics = list_topics(res[0].path / "stereo.mcap")
    assert topics["/stereo/left/camera_info"] == "sensor_msgs/msg/CameraInfo"
    assert topics["/stereo/right/image_raw"].startswith("sensor_msgs/msg/")
    assert not (res[0].path / "left.mp4").exists()


def test_render_frames_off_keeps_physics_and_ground_truth(tmp_path):
    """Rendering does not act on the physics: without per-frame rendering the episode is the same (tracks,
    joints, outcome); it has no images and cannot be written."""
    from dataclasses import replace

    from flowkit.sim.camera import StereoCameraConfig
    from flowkit.sim.episode import EpisodeConfig, run_episode
    from flowkit.sim.record import write_episode

    cfg = EpisodeConfig(task="needle_pickup", seed=3, camera=StereoCameraConfig(width=64, height=48), fps=5.0)
    full = run_episode(cfg)
    bare = run_episode(replace(cfg, render_frames=False))
    assert bare.rgb_left is None and bare.masks_object is None and bare.track_visible is None
    assert bare.num_frames == full.num_frames > 10
    assert np.array_equal(bare.tracks_world_m, full.tracks_world_m)
    assert np.array_equal(bare.robot_joints, full.robot_joints, equal_nan=True)
    assert bare.outcome == full.outcome and full.outcome.success
    with pytest.raises(ConfigError, match="render_frames"):
        write_episode(bare, tmp_path / "ep")


def _episode_reports(events, episode):
    return [(e.stage, e.frames) for e in events if e.episode == episode]


def test_record_reports_progress_with_increasing_counts(tmp_path, recorded):
    """`flowkit sim record` used to be silent for minutes at 640x480: the library reports frames and episodes
    through a callback (the CLI draws the bars), and reporting does not change the episode."""
    cfg0, results0 = recorded
    events = []
    cfg = RecordConfig(task=cfg0.task, robot=cfg0.robot, episodes=2, out=tmp_path, seed=cfg0.seed,
                       resolution=cfg0.resolution, max_frames=cfg0.max_frames)
    results = record(cfg, progress=events.append)
    names = [r.path.name for r in results]
    assert [e.episodes_done for e in events] == sorted(e.episodes_done for e in events)
    assert events[-1].episodes_done == events[-1].episodes_total == 2
    for name, r in zip(names, results):
        reports = _episode_reports(events, name)
        stages = [s for s, _ in reports]
        assert stages[0] == "simulating" and stages[-2:] == ["writing", "done"], stages
        frames = [f for _, f in reports]
        assert frames == sorted(frames) and frames[0] == 0 and frames[-1] == r.num_frames == cfg.max_frames
        assert len({f for s, f in reports if s == "simulating"}) >= 2  # frames reported while simulating
    assert all(e.max_frames == cfg.max_frames for e in events)
    # the reporting driver plays the same expert: the episode recorded without a callback is identical
    same = results[0].path / "gt" / "tracks_world_m.npy"
    np.testing.assert_array_equal(np.load(same), np.load(results0[0].path / "gt" / "tracks_world_m.npy"))
    assert (results[0].path / "prompts.json").read_text() == (results0[0].path / "prompts.json").read_text()


def test_final_rest_appends_motionless_frames_and_keeps_the_outcome():
    """``final_rest_s`` adds round(rest * fps) frames labelled ``rest`` after the expert's script, in which the held
    needle does not move, and the episode before them is the same (tracks and outcome)."""
    from dataclasses import replace

    from flowkit.sim.camera import StereoCameraConfig
    from flowkit.sim.episode import EpisodeConfig, run_episode

    cfg = EpisodeConfig(task="needle_pickup", seed=3, camera=StereoCameraConfig(width=64, height=48), fps=5.0,
                        render_frames=False)
    plain = run_episode(cfg)
    rested = run_episode(replace(cfg, final_rest_s=1.2))
    n = plain.num_frames
    assert rested.num_frames == n + 6  # 1.2 s at 5 fps
    assert rested.phases[:n] == plain.phases and rested.phases[n:] == ["rest"] * 6
    assert np.array_equal(rested.tracks_world_m[:n], plain.tracks_world_m)
    drift_m = np.linalg.norm(rested.tracks_world_m[n:] - rested.tracks_world_m[n - 1], axis=-1).max()
    assert drift_m < 2e-4
    assert plain.outcome.success and rested.outcome.success
    with pytest.raises(ConfigError, match="final_rest_s"):
        EpisodeConfig(task="needle_pickup", final_rest_s=-1.0)


def test_record_with_a_progress_bar_records_the_rest_too(tmp_path):
    """``flowkit sim record`` plays the expert through its reporting driver: the rest is recorded there as well."""
    from flowkit.sim.camera import StereoCameraConfig
    from flowkit.sim.episode import EpisodeConfig, run_episode

    events = []
    res = record(RecordConfig(task="needle_pickup", episodes=1, seed=3, out=tmp_path, resolution=(64, 48), fps=5.0,
                              final_rest_s=1.2), progress=events.append)
    plain = run_episode(EpisodeConfig(task="needle_pickup", seed=3, camera=StereoCameraConfig(width=64, height=48),
                                      fps=5.0, render_frames=False))
    meta = json.loads((res[0].path / "meta.json").read_text())
    assert res[0].num_frames == meta["num_frames"] == plain.num_frames + 6 and meta["final_rest_s"] == 1.2
    phases = json.loads((res[0].path / "gt" / "phases.json").read_text())["phases"]
    assert phases[-6:] == ["rest"] * 6 and res[0].success
    assert any(e.stage == "simulating" for e in events)
