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
    tracks, vis, _, meta = _track(xs, cfg=TracksLkConfig(reacquire_backoff_frames=1))  # retried every frame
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
    _, vis, _, meta = _track([None, 40, 40, None], queries=q, episode="epL", cfg=TracksLkConfig(reacquire_static=False))
    assert not vis[1:3].any()
    # frame 3: the bar is gone but no visible neighbour is left to predict from, so they stay lost
    assert not vis[3].any()
    assert any("epL" in w and "every query is lost at frames 1-3" in w for w in meta.warnings)
    by = meta.meta["lost_by_reason"]
    assert sum(by.values()) == meta.meta["lost_events"] == 2  # each loss counted once, under its first failed check


def test_all_lost_queries_are_reacquired_around_their_last_position():
    # every query under the bar at frames 1-2: no neighbour is visible, so the no-motion prediction
    # (search around the last-seen position) re-acquires them once the bar has gone, where they truly are
    q = np.array([[44.0, 30.0], [45.0, 40.0]])
    tracks, vis, _, meta = _track([None, 40, 40, None, None], queries=q, episode="epL",
                                  cfg=TracksLkConfig(reacquire_backoff_frames=1))
    assert not vis[1:3].any() and vis[3:].all()
    truth = q[None] + VEL[None, None] * np.arange(5)[:, None, None]
    assert np.linalg.norm(tracks[3:] - truth[3:], axis=-1).max() < 0.3
    assert any("every query is lost at frames 1-2" in w for w in meta.warnings)


def test_reacquisition_backs_off_while_the_tool_stays_and_finds_the_query_when_it_leaves():
    # the bar covers both queries at frames 1-4; retried every frame they come back at frame 5, the first
    # free one; with the default back-off (n frames after n failed attempts, at most 4) the attempts at
    # frames 1, 2 and 4 fail and the next is at frame 7: found late, but found, and where they truly are
    q = np.array([[44.0, 30.0], [45.0, 40.0]])
    xs = [None, 40, 40, 40, 40, None, None, None, None, None]
    truth = q[None] + VEL[None, None] * np.arange(len(xs))[:, None, None]
    _, vis1, _, _ = _track(xs, queries=q, cfg=TracksLkConfig(reacquire_backoff_frames=1))
    assert not vis1[1:5].any() and vis1[5:].all()
    tracks, vis, _, _ = _track(xs, queries=q)
    first = int(np.flatnonzero(vis[5:].all(axis=1))[0]) + 5
    assert 5 < first <= 5 + TracksLkConfig().reacquire_backoff_frames - 1 and vis[first:].all()
    assert np.linalg.norm(tracks[first:] - truth[first:], axis=-1).max() < 0.3
    with pytest.raises(Exception, match="reacquire_backoff_frames"):
        TracksLkConfig(reacquire_backoff_frames=0)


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


def test_prediction_from_collinear_neighbours_uses_a_similarity():
    # neighbours along a thin needle (a line with 0.1 px jitter across it), rotated by 0.2 rad, scaled and
    # shifted: an affine fit is unconstrained across the line and throws a point 10 px off it far off, the
    # similarity fitted instead recovers it
    from flowkit.etl.stages.tracks2d import _predict_affine

    rng = np.random.default_rng(0)
    src = np.stack([np.linspace(0.0, 20.0, 6), 0.1 * rng.standard_normal(6)], axis=1)
    th = 0.2
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    dst = src @ R.T * 1.05 + np.array([3.0, -2.0]) + 0.05 * rng.standard_normal((6, 2))
    p = np.array([10.0, 10.0])
    truth = R @ p * 1.05 + np.array([3.0, -2.0])
    assert np.linalg.norm(_predict_affine(src, dst, p, min_spread=0.2) - truth) < 0.5
    assert np.linalg.norm(_predict_affine(src, dst, p, min_spread=0.0) - truth) > 2.0  # the plain affine
    # well spread neighbours keep the affine map (exact here)
    grid = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    A = np.array([[1.1, 0.2], [-0.1, 0.9]])
    assert np.allclose(_predict_affine(grid, grid @ A.T + 1.0, p, min_spread=0.2), A @ p + 1.0)


NEAR_Q = np.array([[40.0, 20.0], [40.0, 35.0], [40.0, 50.0], [60.0, 35.0], [25.0, 35.0], [70.0, 20.0]])
# frames 2-7: a flat bar appears with its left column 2 px right of the u = 40 queries and moves with them
NEAR_X = [None, None] + [40.0 + VEL[0] * t + 2.0 for t in range(2, 8)] + [None, None]


def test_query_next_to_a_tool_stays_visible_with_masked_ncc():
    cfg = TracksLkConfig(tool_margin_px=0, masked_ncc=True)
    tracks, vis, _, meta = _track(NEAR_X, cfg, queries=NEAR_Q)
    truth = NEAR_Q[None] + VEL[None, None] * np.arange(len(NEAR_X))[:, None, None]
    # the bar's appearance breaks LK (forward-backward) but the patch minus the bar's pixels still
    # matches: re-acquired in the same frame, where the point truly is
    assert vis.all()
    assert np.linalg.norm(tracks - truth, axis=-1).max() < 0.6
    assert meta.meta["lost_by_reason"]["forward_backward"] >= 3 and meta.meta["reacquired"] >= 3


def test_query_next_to_a_tool_is_lost_without_masked_ncc():
    # the plain NCC compares the whole patch, a third of which the bar now covers
    _, vis, _, _ = _track(NEAR_X, TracksLkConfig(tool_margin_px=0), queries=NEAR_Q)
    assert not vis[2:8, :3].any() and vis[:, 3:].all()


def test_masked_ncc_search_ignores_covered_pixels_without_bias():
    from flowkit.etl.stages.tracks2d import _ncc_search, _ncc_search_masked, _patch

    gray = (128 + 100 * texture(60, 60, 3)).astype(np.float32)
    tmpl = _patch(gray, np.array([30.0, 30.0]), 5)
    covered = gray.copy()
    covered[:, 32:] = 150.0  # a flat tool from 2 px right of the point
    occ = np.zeros_like(gray)
    occ[:, 31:] = 1.0  # its mask, dilated by 1 px
    pred = np.array([29.0, 31.0])  # prediction 1 px off in each axis
    uv, score = _ncc_search_masked(covered, tmpl, None, occ, pred, 4, 0.5)
    # integer peak exact; the parabola refinement is pulled up to ~0.3 px by the flat tool beside the peak
    assert score > 0.99 and np.linalg.norm(uv - [30.0, 30.0]) < 0.4
    _, plain = _ncc_search(covered, tmpl, pred, 4)
    assert plain < 0.85  # what the unmasked search sees
    # too little left of the patch: no match at all
    occ[:, 27:] = 1.0
    assert _ncc_search_masked(covered, tmpl, None, occ, pred, 4, 0.5)[1] == -1.0


def test_tool_margin_sets_which_queries_next_to_a_tool_count_as_occluded():
    # bar over u in [40, 50) at frame 0: u = 38 is 2 px left of it, u = 41 is under it
    q = np.array([[38.0, 30.0], [41.0, 30.0], [20.0, 30.0]])
    _, vis, _, _ = _track([40, 40], queries=q)  # default tool_margin_px = 0
    assert vis[0].tolist() == [True, False, True]
    _, vis, _, _ = _track([40, 40], queries=q, cfg=TracksLkConfig(tool_margin_px=2))
    assert vis[0].tolist() == [False, False, True]


def test_motion_consistency_flags_a_point_dragged_away_from_its_neighbours():
    from flowkit.etl.stages.tracks2d import _motion_consistent

    p0 = np.array([[u, v] for u in (10.0, 20.0, 30.0) for v in (10.0, 20.0, 30.0)])
    p1 = p0 + np.array([1.0, 0.5])
    p1[4] += np.array([3.5, 0.0])  # the centre point dragged 3.5 px by a tool edge
    ok = np.ones(9, dtype=bool)
    out = _motion_consistent(p0, p1, ok, 8, 3.0)
    assert not out[4] and out[np.arange(9) != 4].all()
    assert _motion_consistent(p0, p1, ok, 8, 4.0).all()
    # too few tracked neighbours to judge: everything passes
    few = np.zeros(9, dtype=bool)
    few[[3, 4, 5]] = True
    assert _motion_consistent(p0, p1, few, 8, 3.0).all()
