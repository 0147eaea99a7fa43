"""disparity: raft and tracks2d: raft (torchvision RAFT): tiny random checkpoints made here, known answers on
mocked flows, refusals that name the field and the fix, and the checkpoint's hash in the runner's cache key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flowkit.errors import ConfigError, PluginUnavailableError
from flowkit.etl.stages import raft
from flowkit.etl.stages.raft import RaftDisparityConfig, RaftDisparityStage, TracksRaft, TracksRaftConfig

from .synth import H, W, default_prompts, make_ctx, scene

torch = pytest.importorskip("torch")
optical_flow = pytest.importorskip("torchvision.models.optical_flow")


def _save(model: str, path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    torch.save(getattr(optical_flow, model)(weights=None, progress=False).state_dict(), path)
    return path


@pytest.fixture(scope="module")
def small_ckpt(tmp_path_factory) -> Path:
    """A randomly initialised raft_small state dict (4 MB)."""
    return _save("raft_small", tmp_path_factory.mktemp("raft") / "raft_small_random.pth")


def _pair(t: int = 0, d: int = 4) -> dict:
    left, _, _ = scene(t)
    right = np.roll(left, -d, axis=1)  # a fronto-parallel scene at d px
    return {"left": left, "right": right}


# ---------------------------------------------------------------------------------------- real model, CPU


def test_disparity_runs_end_to_end_on_cpu_with_declared_outputs(small_ckpt):
    stage = RaftDisparityStage(RaftDisparityConfig(checkpoint=str(small_ckpt), device="cpu", num_flow_updates=2))
    out = list(stage.process_frames(make_ctx(2), {}, iter([_pair(0), _pair(1)])))
    assert len(out) == 2
    for o in out:
        assert set(o) == {"disparity_px", "valid"}
        assert o["disparity_px"].shape == (H, W) and o["disparity_px"].dtype == np.float32
        assert o["valid"].shape == (H, W) and o["valid"].dtype == bool
        np.testing.assert_array_equal(np.isnan(o["disparity_px"]), ~o["valid"])
        assert np.all(o["disparity_px"][o["valid"]] > 0)
    meta = stage.finalize(make_ctx(2))[1].meta
    assert meta["frames"] == 2 and meta["device"] == "cpu" and meta["model"] == "raft_small"
    assert stage.external_files(None) == [small_ckpt]


def test_tracker_runs_end_to_end_on_cpu_with_declared_outputs(small_ckpt):
    queries = np.array([[30.0, 30.0], [40.0, 36.0], [50.0, 40.0]])
    frames = []
    for t in range(3):
        rgb, _, tool = scene(t, blob_velocity=(1.0, 0.0))
        frames.append({"left": rgb, "masks.tool_mask": tool.astype(np.uint8)})
    stage = TracksRaft(TracksRaftConfig(checkpoint=str(small_ckpt), device="cpu", num_flow_updates=2, fb_max_px=1e3))
    ctx = make_ctx(3, prompts=default_prompts())
    out = list(stage.process_frames(ctx, {"queries": {"queries_uv": queries}}, iter(frames)))
    assert len(out) == 3
    for o in out:
        assert o["tracks_uv"].shape == (3, 2) and o["tracks_uv"].dtype == np.float32
        assert o["visible"].shape == (3,) and o["visible"].dtype == bool
        assert o["tool_kp_uv"].shape == (1, 3, 2) and o["tool_kp_uv"].dtype == np.float32
        assert o["tool_kp_visible"].shape == (1, 3) and o["tool_kp_visible"].dtype == bool
        np.testing.assert_array_equal(np.isnan(o["tracks_uv"]).any(-1), ~o["visible"])
        np.testing.assert_array_equal(np.isnan(o["tool_kp_uv"]).any(-1), ~o["tool_kp_visible"])
    np.testing.assert_allclose(out[0]["tracks_uv"], queries)  # frame 0 is the queries


# ---------------------------------------------------------------------------------------- refusals


def _disparity(**cfg) -> list:
    stage = RaftDisparityStage(RaftDisparityConfig(device="cpu", **cfg))
    return list(stage.process_frames(make_ctx(1), {}, iter([_pair()])))


def test_a_missing_or_empty_checkpoint_is_refused_with_the_field_and_where_to_get_weights(tmp_path):
    with pytest.raises(PluginUnavailableError, match=r"disparity\.checkpoint is empty.*download\.pytorch\.org"):
        _disparity(checkpoint="")
    with pytest.raises(PluginUnavailableError, match=r"not found \(disparity\.checkpoint\).*raft_small_C_T_V2"):
        _disparity(checkpoint=str(tmp_path / "nope.pth"))
    with pytest.raises(PluginUnavailableError, match=r"tracks2d\.checkpoint"):
        stage = TracksRaft(TracksRaftConfig(checkpoint=str(tmp_path / "nope.pth"), device="cpu"))
        stage.process_frames(make_ctx(1, prompts=default_prompts()), {"queries": {"queries_uv": np.ones((1, 2))}},
                             iter([]))


def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "weights.pth"
    bad.write_bytes(b"this is not a torch file")
    with pytest.raises(PluginUnavailableError, match=r"weights\.pth is not a torch checkpoint"):
        _disparity(checkpoint=str(bad))


def test_a_raft_large_checkpoint_given_as_raft_small_names_the_model_field(tmp_path):
    large = _save("raft_large", tmp_path / "large.pth")
    with pytest.raises(PluginUnavailableError, match=r"does not fit the raft_small model.*set disparity\.model"):
        _disparity(checkpoint=str(large), model="raft_small")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_cuda_without_a_gpu_is_refused_with_the_fix(small_ckpt):
    stage = RaftDisparityStage(RaftDisparityConfig(checkpoint=str(small_ckpt), device="cuda"))
    with pytest.raises(PluginUnavailableError, match=r"disparity\.device = 'cuda'.*--set disparity\.device=cpu"):
        stage.process_frames(make_ctx(1), {}, iter([_pair()]))


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match=r"disparity\.model must be one of"):
        RaftDisparityConfig(model="raft_medium")
    with pytest.raises(ConfigError, match=r"tracks2d\.num_flow_updates"):
        TracksRaftConfig(num_flow_updates=0)
    with pytest.raises(ConfigError, match=r"tracks2d\.device"):
        TracksRaftConfig(device="tpu")


# ---------------------------------------------------------------------------------------- mocked flows


class _FakeFlow:
    """Stands in for :class:`raft.RaftFlow`: ``fn(image1, image2, index, batch) -> (H, W, 2)`` per item."""

    device = "cpu"

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def flow(self, image1, image2, num_flow_updates):
        self.calls.append(image1.shape)
        return np.stack([self.fn(image1[i], image2[i], i, len(image1)) for i in range(len(image1))]).astype(np.float32)


def _patch(monkeypatch, fn) -> _FakeFlow:
    fake = _FakeFlow(fn)
    monkeypatch.setattr(raft, "load_raft", lambda *a, **k: fake)
    return fake


def test_disparity_is_minus_flow_x_with_lr_vertical_and_border_rejection(monkeypatch):
    d = 5.0

    def fn(img1, img2, i, n):
        h, w = img1.shape[:2]
        f = np.zeros((h, w, 2), np.float32)
        if i < n // 2:  # left -> right
            f[..., 0] = -d
            f[50:60, :, 1] = 3.0  # off the row
        else:  # right -> left: consistent except right columns 40..49
            f[..., 0] = d
            f[:, 40:50, 0] = 1.0
        return f

    _patch(monkeypatch, fn)
    (o,) = _disparity(checkpoint="unused")
    expect = np.ones((H, W), bool)
    expect[:, :5] = False  # the match x - 5 falls off the right image
    expect[:, 45:55] = False  # left x matches right x - 5 in 40..49, whose d_r = 1
    expect[50:60] = False  # |flow_y| = 3 > max_vertical_px
    np.testing.assert_array_equal(o["valid"], expect)
    np.testing.assert_array_equal(o["disparity_px"][expect], d)
    assert np.isnan(o["disparity_px"][~expect]).all()
    # a looser LR tolerance keeps the inconsistent columns
    (o,) = _disparity(checkpoint="unused", lr_max_diff_px=5.0)
    assert o["valid"][:50, 45:55].all()


def test_disparity_matches_only_the_mask_crop_and_invalidates_outside(monkeypatch):
    def fn(img1, img2, i, n):
        f = np.zeros((*img1.shape[:2], 2), np.float32)
        f[..., 0] = -2.0 if i < n // 2 else 2.0
        return f

    fake = _patch(monkeypatch, fn)
    monkeypatch.setattr(raft, "CROP_MIN_PX", 1)  # the exact crop (by default it grows to RAFT's 128 px: below)
    monkeypatch.setattr(raft, "CROP_STEP_PX", 1)
    obj = np.zeros((H, W), np.uint8)
    obj[30:40, 50:60] = 1
    item = {**_pair(), "masks.object_mask": obj, "masks.tool_mask": np.zeros((H, W), np.uint8)}
    stage = RaftDisparityStage(RaftDisparityConfig(checkpoint="unused", device="cpu", roi_margin_px=2))
    (o,) = list(stage.process_frames(make_ctx(1), {}, iter([item])))
    # the crop: rows 28..41, columns from 48 - (fx * B / 30 mm + 1 = 15) = 33 to 61
    assert fake.calls == [(2, 14, 29, 3)]
    expect = np.zeros((H, W), bool)
    expect[28:42, 48:62] = True
    np.testing.assert_array_equal(o["valid"], expect)
    np.testing.assert_array_equal(o["disparity_px"][expect], 2.0)
    monkeypatch.setattr(raft, "CROP_MIN_PX", 128)  # default: the small crop is grown (here to the whole image)
    monkeypatch.setattr(raft, "CROP_STEP_PX", 32)
    fake.calls.clear()
    (o,) = list(stage.process_frames(make_ctx(1), {}, iter([item])))
    assert fake.calls == [(2, H, W, 3)]
    np.testing.assert_array_equal(o["valid"], expect)  # still only the boxes' pixels


def test_a_small_crop_grows_with_image_context_to_rafts_minimum():
    from flowkit.etl.stages.raft import grow_crop

    assert grow_crop((100, 50, 300, 200), 640, 480) == (88, 45, 312, 205)  # 200x150 -> 224x160, centred
    assert grow_crop((600, 400, 640, 480), 640, 480) == (512, 352, 640, 480)  # at the corner: grows inwards
    assert grow_crop((10, 20, 24, 49), 96, 72) == (0, 0, 96, 72)  # the image is smaller than 128 px
    assert grow_crop((0, 0, 0, 0), 96, 72) == (0, 0, 0, 0)  # empty stays empty


TRANSLATION = np.array([2.0, -1.0])  # px / frame


def _track(monkeypatch, queries, T, *, tools=None, fb_bad=None, batch_size=1):
    """Chained tracking on a constant flow of TRANSLATION per frame (backward: its opposite, except in the
    box ``fb_bad`` = (u0, v0, u1, v1) where it is off by 5 px)."""

    def fn(img1, img2, i, n):
        f = np.zeros((*img1.shape[:2], 2), np.float32)
        f[:] = TRANSLATION if i < n // 2 else -TRANSLATION
        if fb_bad is not None and i >= n // 2:
            u0, v0, u1, v1 = fb_bad
            f[v0:v1, u0:u1, 0] += 5.0
        return f

    fake = _patch(monkeypatch, fn)
    frames = [{"left": np.zeros((H, W, 3), np.uint8),
               "masks.tool_mask": tools[t] if tools is not None else np.zeros((H, W), np.uint8)} for t in range(T)]
    stage = TracksRaft(TracksRaftConfig(checkpoint="unused", device="cpu", batch_size=batch_size))
    ctx = make_ctx(T, prompts=default_prompts())
    out = list(stage.process_frames(ctx, {"queries": {"queries_uv": queries}}, iter(frames)))
    tracks = np.stack([o["tracks_uv"] for o in out])
    vis = np.stack([o["visible"] for o in out])
    return tracks, vis, out, stage.finalize(ctx)[1], fake


@pytest.mark.parametrize("batch_size", [1, 3])
def test_chained_tracks_follow_a_known_translation_and_leave_the_image(monkeypatch, batch_size):
    queries = np.array([[20.0, 30.0], [40.5, 20.25], [W - 4.0, 40.0]])
    T = 6
    tracks, vis, out, meta, fake = _track(monkeypatch, queries, T, batch_size=batch_size)
    truth = queries[None] + TRANSLATION[None, None] * np.arange(T)[:, None, None]
    assert vis[:, :2].all()
    np.testing.assert_allclose(tracks[:, :2], truth[:, :2], atol=1e-4)
    # u = W - 4 + 2t leaves the image (u > W - 1) at t = 2 and stays lost
    assert vis[:2, 2].all() and not vis[2:, 2].any() and np.isnan(tracks[2:, 2]).all()
    assert meta.meta["lost_by_reason"]["left_image"] == 1
    # jaw keypoints ride the same flow
    kp0 = default_prompts().tools[0].keypoints()
    np.testing.assert_allclose(out[3]["tool_kp_uv"][0], kp0 + 3 * TRANSLATION, atol=1e-4)
    assert sum(c[0] for c in fake.calls) == 2 * (T - 1)  # one forward and one backward flow per frame step


def test_forward_backward_and_tool_mask_make_points_lost(monkeypatch):
    queries = np.array([[20.0, 30.0], [60.0, 30.0], [40.0, 50.0]])
    tools = [np.zeros((H, W), np.uint8) for _ in range(4)]
    tools[2][40:60, 40:50] = 1  # covers query 2 at frame 2 (it is at (44, 48))
    _, vis, _, meta, _ = _track(monkeypatch, queries, 4, tools=tools, fb_bad=(60, 20, 70, 40))
    assert vis[:, 0].all()
    assert vis[0, 1] and not vis[1:, 1].any()  # its backward flow is 5 px off
    assert vis[:2, 2].all() and not vis[2:, 2].any()  # under the tool at frame 2; not re-acquired after
    assert meta.meta["lost_by_reason"] == {"forward_backward": 1, "left_image": 0, "tool_mask": 1}


def test_batch_size_one_is_causal(monkeypatch):
    """With batch_size 1 each frame is yielded before the next one is read (what flowkit.etl.online needs)."""
    _patch(monkeypatch, lambda img1, img2, i, n: np.zeros((*img1.shape[:2], 2), np.float32))
    read = []

    def frames():
        for t in range(3):
            read.append(t)
            yield {"left": np.zeros((H, W, 3), np.uint8), "masks.tool_mask": np.zeros((H, W), np.uint8)}

    stage = TracksRaft(TracksRaftConfig(checkpoint="unused", device="cpu"))
    gen = stage.process_frames(make_ctx(3, prompts=default_prompts()), {"queries": {"queries_uv": np.ones((1, 2))}},
                               frames())
    for t in range(3):
        next(gen)
        assert read == list(range(t + 1))
    assert TracksRaft.causal and RaftDisparityStage.causal


# ---------------------------------------------------------------------------------------- pipeline, cache


def test_the_stages_are_selected_by_pipeline_config_and_overrides():
    from flowkit.etl.pipeline import load_pipeline, pipeline_from_dict
    from flowkit.etl.registry import get_stage

    assert get_stage("disparity", "raft") is RaftDisparityStage and get_stage("tracks2d", "raft") is TracksRaft
    p = load_pipeline("default", ["tracks2d.impl=raft", "tracks2d.checkpoint=/w/raft_large.pth",
                                  "tracks2d.model=raft_large", "tracks2d.num_flow_updates=6"])
    spec = p.stages[p.index("tracks2d")]
    assert spec.cls is TracksRaft
    assert spec.config == TracksRaftConfig(checkpoint="/w/raft_large.pth", model="raft_large", num_flow_updates=6)
    p = pipeline_from_dict({"stages": {"rectify": {"impl": "opencv", "config": {}},
                                       "disparity": {"impl": "raft", "config": {"checkpoint": "x.pth"}}}})
    assert p.stages[p.index("disparity")].cls is RaftDisparityStage


def test_the_checkpoint_hash_is_in_the_runners_cache_key(tmp_path):
    from flowkit.etl.cache import load_array
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    write_frame_dir_episode(tmp_path / "in" / "ep", SyntheticStereoSpec(width=W, height=H, num_frames=2))
    ckpt = _save("raft_small", tmp_path / "raft.pth", seed=1)
    pipe = tmp_path / "raft.yaml"
    pipe.write_text("name: raft\nstages:\n  rectify: {impl: opencv, config: {}}\n"
                    f"  disparity: {{impl: raft, config: {{checkpoint: '{ckpt}', device: cpu, num_flow_updates: 2}}}}\n")
    opts = ExtractOptions(pipeline=pipe, input=tmp_path / "in", out=tmp_path / "ds", workers=1)

    def run():
        r = extract(opts)
        (e,) = r.episodes
        assert e.ok, e.error
        disp = np.asarray(load_array(r.cache_dir / "episodes" / "ep" / "disparity" / "disparity_px"))
        assert disp.shape == (2, H, W) and disp.dtype == np.float32
        return {s.stage: s.status for s in e.stages}["disparity"]

    assert run() == "computed"
    assert run() == "cached"
    _save("raft_small", ckpt, seed=2)  # other weights, same path
    assert run() == "computed"


@pytest.mark.parametrize("stage", ["tracks2d", "disparity"])
def test_batching_frames_ahead_is_refused_by_the_online_driver_naming_batch_size(stage, tmp_path):
    """batch_size > 1 reads ahead: the online driver refuses the pipeline up front (not in the middle of a
    rollout), naming the field and its value that fixes it; batch_size 1 builds."""
    import json

    from flowkit.errors import ConfigError
    from flowkit.etl.online import OnlinePerception
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    ep = write_frame_dir_episode(tmp_path / "ep", SyntheticStereoSpec(width=96, height=72, num_frames=1))
    (ep / "prompts.json").write_text(json.dumps({"format": "flowkit.prompts", "version": 1, "frame": 0,
                                                 "object": {"points": [[48, 36]]}, "tools": []}))
    sets = (f"{stage}.impl=raft", f"{stage}.checkpoint=unused.pth")
    with pytest.raises(ConfigError, match=rf"stage {stage} \(raft\) cannot run online as configured: "
                                          rf"{stage}.batch_size = 2 reads frames ahead.*{stage}.batch_size=1"):
        OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json", "default",
                                             overrides=(*sets, f"{stage}.batch_size=2"))
    OnlinePerception.from_recording_meta(ep / "calibration.json", ep / "prompts.json", "default", overrides=sets)
