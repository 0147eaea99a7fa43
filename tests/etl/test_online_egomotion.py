"""The online driver with a moving endoscope (``pipelines/moving_camera.yaml``) against the offline runner.

``egomotion: pnp`` is a causal FrameStage: stepping :class:`~flowkit.etl.online.OnlinePerception` through a
recording gives the poses and the lifted outputs that ``flowkit extract`` caches, bit for bit.
``egomotion: recorded`` (a CSV beside a recording) is refused online with its reason and the fix.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.etl.cache import load_array
from flowkit.etl.online import OnlinePerception
from flowkit.etl.stages.egomotion import invert_pose, pose_error

NUM_FRAMES = 10
# per-frame arrays of the stages a moving camera changes; the cache holds each as (T, ...)
PER_FRAME = {
    "egomotion": ("T_cam0_camt_m", "num_inliers", "valid", "reference_frame"),
    "lift3d": ("queries_obj_m", "visibility"),
    "tools": ("jaw_points_obj_m", "jaw_midpoint_obj_m", "jaw_closed", "tool_visible"),
    "pointclouds": ("points_obj_m", "count"),
}


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    """A 160x120, 10-frame needle_pickup recording with a moving endoscope, extracted offline with
    moving_camera and, for the known answer, with the default pipeline (no egomotion, the same disparity)."""
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.io import discover_episodes, open_source
    from flowkit.sim.camera import CameraMotion
    from flowkit.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("online_ego")
    record(RecordConfig(task="needle_pickup", episodes=1, out=root / "videos", resolution=(160, 120), seed=0,
                        max_frames=NUM_FRAMES, camera_motion=CameraMotion(translation_mm=4, rotation_deg=3, period_s=2)))
    ep = next((root / "videos").iterdir())
    spec = discover_episodes(ep)[0]
    caches = {}
    for name, pipeline, overrides, until in (("ego", "moving_camera", (), None),
                                             ("still", "default", ("disparity.use_roi=false",), "lift3d")):
        rep = extract(ExtractOptions(input=ep, out=root / f"ds_{name}", cache=root / f"cache_{name}", pipeline=pipeline,
                                     overrides=overrides, until=until, threads=1, write_dataset=False))
        assert rep.ok, [e.error for e in rep.episodes]
        caches[name] = Path(rep.cache_dir) / "episodes" / spec.name
    frames = [(np.asarray(f.left), np.asarray(f.right)) for f in open_source(spec).frames()]
    return ep, caches, frames


def _cached(cache: Path, stage: str, name: str) -> np.ndarray:
    return np.asarray(load_array(cache / stage / name))


@pytest.fixture(scope="module")
def online(moving):
    """Every frame stepped through one OnlinePerception on moving_camera: (driver, per-frame outputs)."""
    ep, _, frames = moving
    op = OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json", "moving_camera")
    outs = []
    for left, right in frames:
        op.step(left, right)
        outs.append(dict(op.frame_outputs))
    return op, outs


def test_moving_camera_runs_online_with_egomotion_before_the_lift(online):
    op, _ = online
    names = [o.spec.name for o in op.online_stages]
    assert names.index("depth") < names.index("egomotion") < names.index("lift3d")
    assert op.offline_stages == ["splines", "contact"]


def test_online_poses_and_lifted_outputs_equal_the_offline_cache(moving, online):
    _, caches, _ = moving
    _, outs = online
    for stage, names in PER_FRAME.items():
        for name in names:
            offline = _cached(caches["ego"], stage, name)
            assert offline.shape[0] == NUM_FRAMES
            for t in range(NUM_FRAMES):
                got = np.asarray(outs[t][f"{stage}.{name}"])
                assert got.dtype == offline.dtype, f"{stage}.{name}"
                np.testing.assert_array_equal(got, offline[t], err_msg=f"{stage}.{name} frame {t}")
    # the sequence exercises a real motion, estimated at every frame
    T = np.stack([o["egomotion.T_cam0_camt_m"] for o in outs])
    assert np.stack([o["egomotion.valid"] for o in outs]).all()
    rot_deg, trans_mm = pose_error(T[-1], np.eye(4))
    assert rot_deg > 1.0 and trans_mm > 1.0


def test_online_queries_in_the_frame0_camera_are_the_camera_t_lift_moved_by_the_pose(moving, online):
    """Known answer: with egomotion, frame t is lifted with T_world_rect @ T_cam0_camt[t]; without it, with
    T_world_rect. In the frame-0 rectified camera the online lift is therefore T_cam0_camt[t] applied to the
    offline lift of a pipeline without egomotion (the same pixels and depth)."""
    _, caches, _ = moving
    op, outs = online
    T_rect_world = invert_pose(op.rect.T_world_rect)
    origin = np.asarray(op.stage_outputs()["lift3d"]["origin_world_m"], dtype=np.float64)
    np.testing.assert_array_equal(origin, _cached(caches["still"], "lift3d", "origin_world_m"))  # frame 0: T = I

    def in_cam0(q_obj: np.ndarray) -> np.ndarray:
        x_world = np.asarray(q_obj, dtype=np.float64) + origin
        return x_world @ T_rect_world[:3, :3].T + T_rect_world[:3, 3]

    still_q = _cached(caches["still"], "lift3d", "queries_obj_m")
    still_v = _cached(caches["still"], "lift3d", "visibility")
    checked = 0
    for t in range(NUM_FRAMES):
        T = outs[t]["egomotion.T_cam0_camt_m"]
        both = outs[t]["lift3d.visibility"] & still_v[t]
        ego_cam0 = in_cam0(outs[t]["lift3d.queries_obj_m"][both])
        expected = in_cam0(still_q[t][both]) @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(ego_cam0, expected, atol=1e-5, err_msg=f"frame {t}")
        if t > 0:
            checked += int(both.sum())
    assert checked >= 30  # queries visible in both lifts after frame 0 (46 measured at 160x120)


def test_egomotion_warning_counts_the_frames_streamed(moving):
    """Online the stream's length is unknown (ctx.num_frames is 0): the warning counts the frames seen."""
    ep, _, frames = moving
    op = OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json", "moving_camera",
                                              overrides=("egomotion.min_inliers=100000",))
    for left, right in frames[:4]:
        op.step(left, right)
    (w,) = [w for w in op.warnings() if w.startswith("egomotion: ")]
    assert "could not be estimated in 3 of 4 frames (frames 1, 2, 3" in w


def test_recorded_poses_are_refused_online_naming_the_stage_and_the_fix(moving):
    ep = moving[0]
    with pytest.raises(ConfigError, match=r"moving_camera\.yaml: stage egomotion \(recorded\) cannot run online: "
                                          r"egomotion: recorded reads .* CSV beside a recording.*egomotion\.impl=pnp"):
        OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json", "moving_camera",
                                             overrides=("egomotion.impl=recorded",))
