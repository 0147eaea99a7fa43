"""masks: classical segmentation of a synthetic frame (pink textured blob + grey bar) vs truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flowkit.errors import ConfigError, InputError, PluginUnavailableError, StageError
from flowkit.etl.prompts import ObjectPrompt
from flowkit.etl.stages.masks import MasksClassical, MasksClassicalConfig
from flowkit.etl.stages.masks_sam2 import MasksSam2, MasksSam2Config

from .synth import H, W, default_prompts, make_ctx, scene


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _frames(T, **kw):
    frames, truth = [], []
    for t in range(T):
        img, obj, tool = scene(t, **kw)
        frames.append({"left": img, "right": img})
        truth.append((obj & ~tool, tool))
    return frames, truth


def _run(stage, ctx, frames):
    out = list(stage.process_frames(ctx, {}, iter(frames)))
    return out, stage.finalize(ctx)[1]


def test_frame0_and_propagation_match_truth():
    T = 8
    frames, truth = _frames(T, blob_velocity=(1.0, 0.5), tool_x0=70.0, tool_velocity=-2.5)
    ctx = make_ctx(T, prompts=default_prompts(tool_x=74.0))
    out, meta = _run(MasksClassical(), ctx, frames)
    for t, (o, (obj, tool)) in enumerate(zip(out, truth)):
        assert o["object_mask"].dtype == np.uint8 and o["object_mask"].shape == (H, W)
        assert iou(o["object_mask"] > 0, obj) > 0.9, t
        assert iou((o["tool_mask"] & 1) > 0, tool) > 0.9, t
    # by the last frame the tool (u from 52.5) overlaps the blob (u up to 67): the object excludes it
    assert not np.any((out[-1]["object_mask"] > 0) & truth[-1][1])
    # roi: bounding box of object + tool, dilated by 16 px and clipped
    obj0, tool0 = truth[0]
    vs, us = np.nonzero(obj0 | tool0)
    u0, v0, u1, v1 = out[0]["roi"].tolist()
    assert out[0]["roi"].dtype == np.int32
    assert abs(u0 - max(us.min() - 16, 0)) <= 1 and abs(u1 - min(us.max() + 17, W)) <= 1
    assert v0 == 0 and abs(v1 - min(vs.max() + 17, H)) <= 1
    assert meta.warnings == []


def test_points_only_prompt_without_box():
    frames, truth = _frames(1)
    p = default_prompts()
    p = dataclasses.replace(p, object=ObjectPrompt(points=((40.0, 36.0), (30.0, 30.0), (50.0, 40.0))))
    out, _ = _run(MasksClassical(), make_ctx(1, prompts=p), frames)
    assert iou(out[0]["object_mask"] > 0, truth[0][0]) > 0.85


def test_prompt_on_the_tool_gives_an_empty_mask_error_naming_the_episode():
    frames, _ = _frames(1)
    p = dataclasses.replace(default_prompts(), object=ObjectPrompt(points=((74.0, 20.0),)), episode="epM")
    with pytest.raises(StageError, match=r"\[episode epM\]\[stage masks\].*empty object mask.*move the prompt"):
        _run(MasksClassical(), make_ctx(1, prompts=p, episode="epM"), frames)


def test_tool_prompt_off_the_tool_is_an_error():
    frames, _ = _frames(1)
    p = default_prompts(tool_x=10.0)  # jaw prompts on the olive background (saturated)
    with pytest.raises(StageError, match="psm1.*move the jaw prompts"):
        _run(MasksClassical(MasksClassicalConfig(tool_max_saturation=40)), make_ctx(1, prompts=p), frames)


def test_missing_and_outside_prompts_are_input_errors():
    frames, _ = _frames(1)
    with pytest.raises(InputError, match="episode epN.*needs frame-0 prompts.*write prompts.json"):
        MasksClassical().process_frames(make_ctx(1, episode="epN"), {}, iter(frames))
    p = dataclasses.replace(default_prompts(), object=ObjectPrompt(points=((120.0, 10.0),)))
    with pytest.raises(InputError, match=r"object.points \(120, 10\) is outside"):
        MasksClassical().process_frames(make_ctx(1, prompts=p), {}, iter(frames))


def test_sam2_refuses_clearly_when_unavailable(tmp_path):
    stage = MasksSam2(MasksSam2Config(checkpoint=str(tmp_path / "missing.pt")))
    with pytest.raises(PluginUnavailableError, match="masks: sam2.*masks: classical"):
        stage.process_frames(make_ctx(1, prompts=default_prompts()), {}, iter([]))


def _thin_scene(t: int, velocity: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 3-pixel-wide green arc (a needle) sliding right over the olive background, and the grey tool."""
    import cv2

    img, _, tool = scene(0, tool_x0=80.0)
    bg = scene(0, blob_axes=(0.1, 0.1), tool_x0=80.0)[0]  # the background without the blob
    needle = np.zeros((H, W), np.uint8)
    cv2.ellipse(needle, (round(30 + velocity * t), 40), (18, 12), 0, 200, 340, 1, 3)
    img = bg.copy()
    img[needle > 0] = (60, 200, 90)
    return img, needle > 0, tool


def test_thin_object_survives_colour_refinement():
    T = 10
    frames, truth = [], []
    for t in range(T):
        img, obj, _ = _thin_scene(t)
        frames.append({"left": img, "right": img})
        truth.append(obj)
    p = dataclasses.replace(
        default_prompts(tool_x=84.0), object=ObjectPrompt(points=((30.0, 28.5),), box=(10.0, 24.0, 50.0, 38.0))
    )
    ctx = make_ctx(T, prompts=p)
    out, _ = _run(MasksClassical(), ctx, frames)
    ious = [iou(o["object_mask"] > 0, g) for o, g in zip(out, truth)]
    assert min(ious) > 0.6, ious
    # the box roi follows the arc
    assert out[-1]["roi"][0] > out[0]["roi"][0]


def test_grabcut_refinement_and_whole_image_window_still_track_the_blob():
    T = 5
    frames, truth = _frames(T, blob_velocity=(1.0, 0.5), tool_x0=70.0, tool_velocity=-2.5)
    cfg = MasksClassicalConfig(refine="grabcut", window_margin_px=-1, flow="farneback")
    out, _ = _run(MasksClassical(cfg), make_ctx(T, prompts=default_prompts(tool_x=74.0)), frames)
    for o, (obj, tool) in zip(out, truth):
        assert iou(o["object_mask"] > 0, obj) > 0.85
        assert iou((o["tool_mask"] & 1) > 0, tool) > 0.9


@pytest.mark.parametrize(
    "field, value",
    [("refine", "snakes"), ("dis_preset", "slow"), ("color_update", 1.5), ("window_margin_px", -2), ("color_band_px", -1)],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        MasksClassicalConfig(**{field: value})


def test_warping_several_masks_at_once_equals_one_by_one():
    from flowkit.etl.stages.masks import _warp, _warp_many

    rng = np.random.default_rng(0)
    flow = rng.normal(0, 2.0, (H, W, 2)).astype(np.float32)
    masks = [rng.random((H, W)) > 0.6 for _ in range(6)]  # 6: one remap of 4 channels, one of 2
    for n in (1, 2, 3, 6):
        got = _warp_many(masks[:n], flow)
        assert len(got) == n
        for g, m in zip(got, masks[:n]):
            np.testing.assert_array_equal(g, _warp(m, flow))


def test_grabcut_does_not_depend_on_opencv_rng_state():
    """GrabCut's k-means++ draws from OpenCV's per-thread RNG: without a reset, an episode's masks would
    depend on the episodes run before it in the same process (and so on --workers)."""
    import cv2

    yy, xx = np.mgrid[0:48, 0:64]
    img = (np.stack([xx * 4, yy * 5, xx * yy], axis=-1) % 256).astype(np.uint8)  # k-means has local optima here
    gc = np.full((48, 64), cv2.GC_PR_BGD, np.uint8)
    gc[12:36, 16:48] = cv2.GC_PR_FGD
    gc[:3] = cv2.GC_BGD
    stage = MasksClassical()
    results = []
    for seed in (0, 5, 1234):
        cv2.setRNGSeed(seed)  # an earlier episode / stage leaves the RNG anywhere
        results.append(stage._grabcut(img, gc.copy()))
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])


def test_clicks_on_the_background_are_refused():
    """A click on the olive background grew a mask over 81 % of the scene that extracted and validated."""
    frames, _ = _frames(1)
    p = dataclasses.replace(default_prompts(), object=ObjectPrompt(points=((8.0, 64.0),)), episode="epB")
    with pytest.raises(InputError, match=r"episode epB\): object.points \[\[8.0, 64.0\]\] look like clicks on the "
                                         r"background: the object mask they give at frame 0 covers 81 % of the 96x72 image"):
        _run(MasksClassical(), make_ctx(1, prompts=p, episode="epB"), frames)


def test_a_box_clipped_at_the_border_is_a_stage_warning():
    """Issue 13 §4: the clipped prompt box is reported in the stage's warnings (manifest, flowkit extract),
    not only through Python's warning filter; the stage runs on the clipped box."""
    frames, truth = _frames(2)
    p = default_prompts()
    p = dataclasses.replace(p, object=dataclasses.replace(p.object, box=(-10.0, 20.0, 62.0, 52.0)))
    out, info = _run(MasksClassical(), make_ctx(2, prompts=p), frames)
    assert any("crosses" in w and "clipped to [0, 20, 62, 52]" in w for w in info.warnings), info.warnings
    assert iou(out[0]["object_mask"] > 0, truth[0][0]) > 0.8
