"""tracks2d: LK on a translating texture (sub-pixel), loss under a tool, re-acquisition, refusals."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flowkit.errors import PluginUnavailableError, StageError
from flowkit.etl.stages.tracks2d import TracksCotracker, TracksLitetracker, TracksLk, TracksLkConfig

from .synth import H, W, default_prompts, make_ctx, texture

VEL = np.array([0.6, 0.35])  # px / frame


def _frame(t: int, tool_x0: float | None):
    """Tissue texture filling the image, translating by VEL * t; optional flat grey bar at u >= tool_x0."""
    big = texture(H + 40, W + 40, 5)
    M = np.float32([[1, 0, 20 - VEL[0] * t], [0, 1, 20 - VEL[1] * t]])
    tex = cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    img = np.stack([200 + 50 * tex, 90 + 50 * tex, 110 + 50 * tex], axis=-1)
    tool = np.zeros((H, W), np.uint8)
    if tool_x0 is not None:
        x0 = round(tool_x0)
        tool[:, x0 : x0 + 10] = 1
        img[tool > 0] = 150
    return {"left": np.clip(img, 0, 255).astype(np.uint8), "masks.tool_mask": tool}


QUERIES = np.array([[u, v] for u in (25.0, 40.0, 55.0, 70.0) for v in (20.0, 35.0, 50.0)])


def _track(tool_x0s, cfg=None, queries=QUERIES, episode="ep0"):
    T = len(tool_x0s)
    ctx = make_ctx(T, prompts=default_prompts(tool_x=80.0), episode=episode)
    stage = TracksLk(cfg or TracksLkConfig())
    frames = [_frame(t, x) for t, x in enumerate(tool_x0s)]
    out = list(stage.process_frames(ctx, {"queries": {"queries_uv": queries}}, iter(frames)))
    tracks = np.stack([o["tracks_uv"] for o in out])
    vis = np.stack([o["visible"] for o in out])
    return tracks, vis, out, stage.finalize(ctx)[1]


def test_translating_texture_subpixel_accuracy():
    tracks, vis, out, meta = _track([None] * 12)
    assert tracks.shape == (12, 12, 2) and tracks.dtype == np.float32
    truth = QUERIES[None] + VEL[None, None] * np.arange(12)[:, None, None]
    assert vis.all()
    err = np.linalg.norm(tracks - truth, axis=-1)
    assert err.max() < 0.15  # pixels, after 11 frames of 0.69 px motion
    assert out[0]["tool_kp_uv"].shape == (1, 3, 2) and out[0]["tool_kp_visible"].shape == (1, 3)
    assert meta.warnings == []


def test_tool_covers_points_then_leaves_and_they_are_reacquired():
    # the bar sits over column u in [40, 50) at frames 3..6 and is gone afterwards
    xs = [None, None, None, 40, 40, 40, 40, None, None, None]
    tracks, vis, _, meta = _track(xs)
    truth = QUERIES[None] + VEL[None, None] * np.arange(10)[:, None, None]
    covered = QUERIES[:, 0] == 40.0  # the u = 40 column (it drifts to u ~ 42-44 under the bar)
    under = np.flatnonzero(covered)
    assert not vis[3:7, under].any() and np.all(np.isnan(tracks[3:7, under]))
    others = np.flatnonzero(~covered)
    assert vis[:, others].all()
    far = np.flatnonzero((QUERIES[:, 0] == 25.0) | (QUERIES[:, 0] == 70.0))
    assert np.linalg.norm(tracks[:, far] - truth[:, far], axis=-1).max() < 0.25
    # the u = 55 column is 5 px from the static bar: its LK window straddles the bar's edge (a known bias)
    assert np.linalg.norm(tracks[:, others] - truth[:, others], axis=-1).max() < 1.0
    # re-acquired once the bar is gone, at sub-pixel accuracy
    assert vis[7:, under].all()
    assert np.linalg.norm(tracks[7:, under] - truth[7:, under], axis=-1).max() < 0.5
    assert meta.meta["reacquired"] >= under.size


def test_no_reacquisition_when_disabled():
    xs = [None, None, 40, 40, None, None]
    _, vis, _, _ = _track(xs, TracksLkConfig(reacquire=False))
    under = np.flatnonzero(QUERIES[:, 0] == 40.0)
    assert not vis[2:, under].any()


def test_every_query_lost_warns_naming_the_episode():
    q = np.array([[44.0, 30.0], [45.0, 40.0]])
    _, vis, _, meta = _track([None, 40, 40, None], queries=q, episode="epL")
    assert not vis[1:3].any()
    # frame 3: the bar is gone but no visible neighbour is left to predict from, so they stay lost
    assert not vis[3].any()
    assert any("epL" in w and "every query is lost at frames 1-3" in w for w in meta.warnings)


def test_every_query_under_a_tool_at_frame_0_is_an_error():
    with pytest.raises(StageError, match=r"\[episode epT\]\[stage tracks2d\].*every query is covered"):
        _track([40, 40], queries=np.array([[44.0, 30.0]]), episode="epT")


def test_plugins_refuse_clearly():
    ctx = make_ctx(1, prompts=default_prompts())
    inputs = {"queries": {"queries_uv": QUERIES}}
    with pytest.raises(PluginUnavailableError, match="tracks2d: cotracker.*tracks2d: lk"):
        TracksCotracker().process_frames(ctx, inputs, iter([]))
    with pytest.raises(PluginUnavailableError, match="tracks2d: litetracker.*tracks2d: lk"):
        TracksLitetracker().process_frames(ctx, inputs, iter([]))
