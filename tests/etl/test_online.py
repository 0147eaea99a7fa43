"""The online driver (flowkit.etl.online) against the offline runner on one tiny simulated recording.

The main check: stepping OnlinePerception through a recording's frames gives, frame by frame, exactly the
arrays ``flowkit extract`` caches for the causal stages (masks, disparity, depth, queries, 2D tracks,
lift, tools, point clouds): one pipeline, two drivers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flowkit.errors import ConfigError, InputError, StageError
from flowkit.etl.cache import load_array
from flowkit.etl.online import OnlinePerception, _PushFeed
from flowkit.etl.runner import ExtractOptions, extract

NUM_FRAMES = 8
# (stage, per-frame arrays) of every causal stage; the cache holds each as (T, ...).
PER_FRAME = {
    "masks": ("object_mask", "tool_mask", "roi"),
    "disparity": ("disparity_px", "valid"),
    "depth": ("depth_m",),
    "tracks2d": ("tracks_uv", "visible", "tool_kp_uv", "tool_kp_visible"),
    "lift3d": ("queries_obj_m", "visibility"),
    "tools": ("jaw_points_obj_m", "jaw_midpoint_obj_m", "jaw_opening_m", "jaw_closed", "tool_visible"),
    "pointclouds": ("points_obj_m", "count"),
}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """One 160x120 needle_pickup recording of 8 frames, extracted offline (cache only, no dataset)."""
    from flowkit.io import discover_episodes, open_source
    from flowkit.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("online")
    record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=1, out=root / "videos", seed=0,
                        resolution=(160, 120), max_frames=NUM_FRAMES))
    ep = next((root / "videos").iterdir())
    report = extract(ExtractOptions(input=ep, out=root / "ds", threads=1, write_dataset=False))
    assert report.ok, [e.error for e in report.episodes]
    spec = discover_episodes(ep)[0]
    frames = [(np.asarray(f.left), np.asarray(f.right)) for f in open_source(spec).frames()]
    cache = Path(report.cache_dir) / "episodes" / spec.name
    return ep, cache, frames


def _cached(cache: Path, stage: str, name: str) -> np.ndarray:
    return np.asarray(load_array(cache / stage / name))


@pytest.fixture(scope="module")
def online_run(recording):
    """Every frame stepped through one OnlinePerception: (observations, per-frame stage outputs, frame-0 arrays)."""
    ep, _, frames = recording
    op = OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json")
    obs, outs, episode = [], [], None
    for left, right in frames:
        obs.append(op.step(left, right))
        outs.append(dict(op.frame_outputs))
        episode = episode or op.stage_outputs()
    return op, obs, outs, episode


def test_online_stage_outputs_equal_the_offline_cache_frame_by_frame(recording, online_run):
    _, cache, frames = recording
    _, _, outs, episode = online_run
    assert len(outs) == len(frames) == NUM_FRAMES
    for stage, names in PER_FRAME.items():
        for name in names:
            offline = _cached(cache, stage, name)
            assert offline.shape[0] == NUM_FRAMES
            for t in range(NUM_FRAMES):
                online = np.asarray(outs[t][f"{stage}.{name}"])
                assert online.dtype == offline.dtype, f"{stage}.{name}"
                np.testing.assert_array_equal(online, offline[t], err_msg=f"{stage}.{name} frame {t}")
    # whole-episode arrays fixed at frame 0: the queries and the object frame's origin
    for stage, name in (("queries", "queries_uv"), ("queries", "queries_rect_m"), ("lift3d", "origin_world_m")):
        np.testing.assert_array_equal(episode[stage][name], _cached(cache, stage, name), err_msg=f"{stage}.{name}")
    # the recording exercises what matters: tracked queries, a tool that closes, a non-empty cloud
    assert _cached(cache, "tracks2d", "visible").any() and _cached(cache, "pointclouds", "count").min() > 0


def test_observation_follows_the_dataset_conventions(recording, online_run):
    _, cache, _ = recording
    op, obs, _, _ = online_run
    points = _cached(cache, "pointclouds", "points_obj_m")
    vis = _cached(cache, "lift3d", "visibility")
    q = _cached(cache, "lift3d", "queries_obj_m")
    k_real = q.shape[1]
    assert k_real < 64  # the frame-0 needle mask gives fewer than queries.num_queries: padding is exercised
    last = np.zeros((64, 3), np.float32)
    for t, o in enumerate(obs):
        assert o.frame_index == t
        np.testing.assert_array_equal(o.cloud_obj_m, np.where(np.isfinite(points[t]), points[t], 0.0))
        np.testing.assert_array_equal(o.cloud_prev_obj_m, obs[max(t - 1, 0)].cloud_obj_m)
        assert o.cloud_obj_m.shape == (1024, 3) and o.cloud_count == int(_cached(cache, "pointclouds", "count")[t])
        # Q_t: lifted positions where visible, the last lifted one where lost, 0 before any and for padding
        last[:k_real][vis[t]] = q[t][vis[t]]
        np.testing.assert_array_equal(o.queries_obj_m, last)
        np.testing.assert_array_equal(o.query_visible, np.r_[vis[t], np.zeros(64 - k_real, bool)])
        np.testing.assert_array_equal(o.query_valid, np.arange(64) < k_real)
        np.testing.assert_array_equal(o.jaw_closed, _cached(cache, "tools", "jaw_closed")[t])
        np.testing.assert_array_equal(o.jaw_midpoint_obj_m, _cached(cache, "tools", "jaw_midpoint_obj_m")[t])
        np.testing.assert_array_equal(o.jaw_valid, _cached(cache, "tools", "tool_visible")[t])
        np.testing.assert_array_equal(o.origin_world_m, _cached(cache, "lift3d", "origin_world_m"))
        np.testing.assert_array_equal(o.T_world_cam, op.calibration.T_world_cam)
        assert set(o.timings_ms) >= {"masks", "tracks2d", "pointclouds", "total"}
        assert "splines" not in o.timings_ms and "contact" not in o.timings_ms
    # the recording exercises the hold rule (queries lost after being seen) and a closed jaw
    seen_before = np.logical_or.accumulate(vis, axis=0)[:-1]
    assert (~vis[1:] & seen_before).any()
    assert _cached(cache, "tools", "jaw_closed").any()


def test_whole_episode_stages_are_offline_only(online_run):
    op = online_run[0]
    # the frame-0 warnings reach the deploy loop as they reach the offline report
    assert any(w.startswith("queries: ") and "fewer than queries.num_queries=64" in w for w in op.warnings())
    assert op.offline_stages == ["splines", "contact"]
    assert [o.spec.name for o in op.online_stages] == ["rectify", "masks", "disparity", "depth", "queries",
                                                        "tracks2d", "lift3d", "tools", "pointclouds"]


def test_reset_starts_over_and_counts_override_k_and_n(recording):
    ep, _, frames = recording
    op = OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json",
                                              num_queries=16, num_points=256)
    first = op.step(*frames[0])
    op.step(*frames[1])
    op.reset()
    again = op.step(*frames[0])
    assert again.frame_index == 0 and op.frame_index == 1
    for name in ("cloud_obj_m", "queries_obj_m", "query_visible", "origin_world_m"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name), err_msg=name)
    assert first.cloud_obj_m.shape == (256, 3) and first.queries_obj_m.shape == (16, 3)
    assert first.query_valid.all()  # 16 queries fit in the frame-0 mask: no padding


def test_wrong_image_shape_or_dtype_is_an_input_error_naming_the_calibration(recording):
    ep, _, frames = recording
    op = OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json")
    left, right = frames[0]
    with pytest.raises(InputError, match=r"left_rgb is \(120, 162, 3\) uint8 but the calibration says 160x120.*"
                                         r"calibration.json: image_size"):
        op.step(np.zeros((120, 162, 3), np.uint8), right)
    with pytest.raises(InputError, match=r"right_rgb is \(120, 160\) uint8"):
        op.step(left, right[..., 0])
    with pytest.raises(InputError, match=r"right_rgb is \(120, 160, 3\) float32"):
        op.step(left, right.astype(np.float32))
    assert op.frame_index == 0  # nothing ran


def test_a_whole_clip_stage_is_refused(recording):
    ep = recording[0]
    with pytest.raises(ConfigError, match=r"stage lift3d \(stereo\) cannot run online.*'masks'"):
        OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json",
                                             overrides=("masks.impl=sam2",))


def test_push_feed_refuses_a_stage_that_reads_ahead():
    feed = _PushFeed("tracks2d", "whole_clip")

    def reads_all(frames):
        items = list(frames)  # what a whole-clip model does
        yield from items

    gen = reads_all(feed)
    feed.push({"left": np.zeros((2, 2, 3), np.uint8)}, 0)
    with pytest.raises(StageError, match=r"tracks2d: whole_clip asked for frame 1 before yielding frame 0: it is not causal"):
        next(gen)


def test_the_jaw_carry_online_needs_the_tools_stage_online(recording):
    import dataclasses

    from flowkit.calib.loaders import load_calibration
    from flowkit.etl.pipeline import load_pipeline
    from flowkit.etl.prompts import load_prompts

    ep, _, frames = recording
    calib, prompts = load_calibration(ep / "calibration.json"), load_prompts(ep / "prompts.json", episode=ep.name)
    on = load_pipeline("default", ("splines.carry_radius_mm=6",))
    op = OnlinePerception(calib, prompts, on)
    assert op.carry_radius_m == pytest.approx(0.006)
    op.step(*frames[0])  # runs; nothing is lost at frame 0, so nothing is carried
    n = op.num_tools
    # The robot's own jaw state: one row per prompted tool, else a clear error naming the arrays.
    with pytest.raises(InputError, match="one row per prompted tool"):
        op.step(*frames[1], jaw_midpoint_world_m=np.zeros((n + 1, 3)), jaw_closed=np.zeros(n + 1, bool))
    assert op.frame_index == 1  # refused before any stage ran
    op.reset()
    obs = op.step(*frames[0], jaw_midpoint_world_m=np.zeros((n, 3)), jaw_closed=np.zeros(n, bool))
    assert op._carry is not None and op._carry.trust_jaw and obs.query_visible.any()
    no_tools = dataclasses.replace(on, stages=tuple(s for s in on.stages if s.name not in ("tools", "contact")))
    with pytest.raises(ConfigError, match="carry_radius_mm > 0 needs the tools stage online"):
        OnlinePerception(calib, prompts, no_tools)
