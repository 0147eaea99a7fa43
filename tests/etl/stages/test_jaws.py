"""Jaw-tip detection from a drawn tool silhouette (known answer), and its use inside tracks2d."""

from __future__ import annotations

import cv2
import numpy as np

from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt
from flowkit.etl.stages.tracks2d import TracksLk, TracksLkConfig
from flowkit.geometry.jaws import assign_tips, detect_jaw_tips

from .synth import H, W, make_ctx

BASE = np.array([60.0, 36.0])
L = 24.0  # projected jaw length, px


def _tool(half_angle_deg: float, *, shape=(H, W), base=BASE, length=L) -> tuple[np.ndarray, np.ndarray]:
    """A clevis disk (r = 5) at ``base``, a shaft to the right, two 3 px jaw bars pointing left, opened by
    +-half_angle; returns (mask (H, W) bool, true tips (2, 2) px, counter-clockwise one first)."""
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, (int(base[0]), int(base[1])), 5, 1, -1)
    cv2.rectangle(m, (int(base[0]), int(base[1]) - 6), (shape[1] - 1, int(base[1]) + 6), 1, -1)
    tips = []
    for s in (+1, -1):
        a = np.radians(180.0 - s * half_angle_deg)  # v axis points down: +angle is counter-clockwise
        tip = base + length * np.array([np.cos(a), -np.sin(a)])
        cv2.line(m, (int(base[0]), int(base[1])), (int(round(tip[0])), int(round(tip[1]))), 1, 3)
        tips.append(tip)
    return m > 0, np.array(tips)


def test_open_jaw_two_tips_known_answer():
    mask, truth = _tool(25.0)
    det = detect_jaw_tips(mask, BASE, np.array([-1.0, 0.0]), length_px=L)
    assert det is not None and det.open
    err = np.linalg.norm(assign_tips(det.tips_uv, truth) - truth, axis=1)
    assert err.max() < 2.0, err  # pixels; the bars are 3 px wide with round caps
    assert det.distal_dir[0] < -0.95  # the jaws point left


def test_closed_jaw_single_bar_gives_equal_tips():
    mask, truth = _tool(0.0)
    det = detect_jaw_tips(mask, BASE, np.array([-1.0, 0.3]), length_px=L)
    assert det is not None and not det.open
    np.testing.assert_allclose(det.tips_uv[0], det.tips_uv[1])
    assert np.linalg.norm(det.tips_uv[0] - truth[0]) < 2.0


def test_excluded_pixels_and_no_protrusion():
    mask, truth = _tool(25.0)
    exclude = np.zeros_like(mask)
    exclude[: int(BASE[1]), : int(BASE[0]) - 8] = True  # hide the upper branch's outer part
    det = detect_jaw_tips(mask, BASE, np.array([-1.0, 0.0]), length_px=L, exclude=exclude)
    assert det is not None and not det.open  # only the lower branch remains a tip
    assert np.linalg.norm(det.tips_uv[0] - truth[1]) < 2.0
    body_only = np.zeros_like(mask)
    cv2.circle(body_only.view(np.uint8), (int(BASE[0]), int(BASE[1])), 8, 1, -1)
    assert detect_jaw_tips(body_only, BASE, np.array([-1.0, 0.0]), length_px=L) is None
    assert detect_jaw_tips(mask, np.array([np.nan, 1.0]), np.array([-1.0, 0.0]), length_px=L) is None


def test_assign_tips_keeps_identity():
    tips = np.array([[0.0, 0.0], [10.0, 0.0]])
    np.testing.assert_array_equal(assign_tips(tips, np.array([[9.0, 1.0], [1.0, 1.0]])), tips[::-1])
    np.testing.assert_array_equal(assign_tips(tips, np.array([[1.0, 1.0], [9.0, 1.0]])), tips)
    np.testing.assert_array_equal(assign_tips(tips, np.full((2, 2), np.nan)), tips)


def _jaw_frame(half_angle_deg: float, dx: float):
    """Textured red tissue with a grey tool drawn at BASE + (dx, 0); the tool mask covers only the body
    (as the classical masks often do), so the jaws must come from the metal-colour silhouette."""
    base = BASE + np.array([dx, 0.0])
    mask, truth = _tool(half_angle_deg, base=base)
    rng = np.random.default_rng(0)
    img = np.empty((H, W, 3), np.uint8)
    img[...] = (190, 60, 60)
    img[..., 1] = np.clip(60 + rng.normal(0, 10, (H, W)), 0, 255).astype(np.uint8)
    img[mask] = (140, 140, 140)
    body = np.zeros((H, W), np.uint8)
    cv2.circle(body, (int(base[0]), int(base[1])), 6, 1, -1)
    body[int(base[1]) - 6 : int(base[1]) + 7, int(base[0]) :] = 1
    return {"left": img, "masks.tool_mask": body, "masks.object_mask": np.zeros((H, W), np.uint8)}, truth, base


def test_tracks2d_detects_opening_jaws_that_lk_alone_loses():
    angles = [0.0, 10.0, 20.0, 30.0, 30.0, 15.0, 0.0]
    frames, truths = [], []
    for t, a in enumerate(angles):
        f, truth, _ = _jaw_frame(a, -0.5 * t)
        frames.append(f)
        truths.append(truth)
    tip0 = truths[0][0]
    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=(tuple(tip0), tuple(tip0)), jaw_base=tuple(BASE)),),
    )
    ctx = make_ctx(len(angles), prompts=prompts)
    queries = {"queries": {"queries_uv": np.array([[10.0, 10.0], [20.0, 60.0]])}}
    out = list(TracksLk(TracksLkConfig()).process_frames(ctx, queries, iter(frames)))
    for t, o in enumerate(out):
        assert o["tool_kp_visible"][0].all()
        tips = o["tool_kp_uv"][0, :2].astype(np.float64)
        err = np.linalg.norm(assign_tips(tips, truths[t]) - truths[t], axis=1)
        assert err.max() < 2.5, (t, err)
    # The opening follows the drawn angle: 2 L sin(half angle).
    opening = [np.linalg.norm(o["tool_kp_uv"][0, 0] - o["tool_kp_uv"][0, 1]) for o in out]
    np.testing.assert_allclose(opening, 2 * L * np.sin(np.radians(angles)), atol=2.5)


def test_point_on_ray_at_distance_known_answers():
    from flowkit.geometry.jaws import point_on_ray_at_distance

    center = np.array([0.0, 0.0, 0.1])
    ray = np.array([0.05, 0.0, 1.0])  # the point (0.005, 0, 0.1) is 5 mm from the centre
    p = point_on_ray_at_distance(ray, center, 0.005, z_ref=0.1)
    np.testing.assert_allclose(p, [0.005, 0.0, 0.1], atol=1e-9)  # of the two roots (0.1, 0.0995), the one nearer z_ref
    # a 10 mm bar: two solutions, in front of and behind the centre; z_ref chooses
    front = point_on_ray_at_distance(ray, center, 0.010, z_ref=0.09)
    back = point_on_ray_at_distance(ray, center, 0.010, z_ref=0.11)
    for q in (front, back):
        np.testing.assert_allclose(np.linalg.norm(q - center), 0.010, rtol=1e-9)
        np.testing.assert_allclose(q[:2] / q[2], ray[:2], rtol=1e-9)  # on the ray
    assert front[2] < 0.1 < back[2]
    # beyond reach (the ray passes 10 mm from the centre, the bar is 5 mm): at 5 mm towards the ray
    far = point_on_ray_at_distance(np.array([0.1, 0.0, 1.0]), center, 0.005, z_ref=0.1)
    np.testing.assert_allclose(np.linalg.norm(far - center), 0.005, rtol=1e-9)
    assert far[0] > 0.004


def test_branch_cut_off_from_the_body_is_not_a_tip():
    # Closed, foreshortened jaw (14 px) holding a needle that continues to 28 px; the object mask covers
    # the needle's middle, so its far end is a separate piece: not a branch (it does not touch the body).
    m = np.zeros((H, W), np.uint8)
    cv2.circle(m, (int(BASE[0]), int(BASE[1])), 5, 1, -1)
    cv2.rectangle(m, (int(BASE[0]), int(BASE[1]) - 6), (W - 1, int(BASE[1]) + 6), 1, -1)
    cv2.line(m, (int(BASE[0]), int(BASE[1])), (int(BASE[0]) - 28, int(BASE[1])), 1, 3)
    exclude = np.zeros((H, W), bool)
    exclude[:, int(BASE[0]) - 19:int(BASE[0]) - 15] = True
    from flowkit.geometry.jaws import JawDetectorParams

    kw = {"length_px": L, "exclude": exclude}
    near = detect_jaw_tips(m > 0, BASE, np.array([-1.0, 0.0]), **kw)
    assert near is not None
    assert np.all(np.abs(near.tips_uv[:, 0] - (BASE[0] - 15)) <= 1.5), near.tips_uv  # the end next to the cut
    far = detect_jaw_tips(m > 0, BASE, np.array([-1.0, 0.0]), params=JawDetectorParams(attached_only=False), **kw)
    assert far is not None and far.tips_uv[0, 0] < BASE[0] - 25  # without the rule the needle's end wins


def test_motion_gate_holds_a_jumping_tip_for_a_few_frames_then_accepts():
    from flowkit.etl.stages.tracks2d import gate_tips

    prev = np.array([[-20.0, 2.0], [-20.0, -2.0]])
    small = prev + np.array([[3.0, 0.0], [0.0, 3.0]])
    rel, held = gate_tips(small, prev, 0, gate_px=12.0, max_held=2)
    np.testing.assert_array_equal(rel, small)  # moved 3 px < 12: accepted
    assert held == 0
    jump = prev + np.array([[-25.0, 0.0], [0.0, 0.0]])  # one tip ran 25 px along a needle
    held = 0
    for expect_held in (1, 2):
        rel, held = gate_tips(jump, prev, held, gate_px=12.0, max_held=2)
        np.testing.assert_array_equal(rel, prev)
        assert held == expect_held
    rel, held = gate_tips(jump, prev, held, gate_px=12.0, max_held=2)  # third frame in a row: accept
    np.testing.assert_array_equal(rel, jump)
    assert held == 0
    rel, _ = gate_tips(jump, np.full((2, 2), np.nan), 0, gate_px=12.0, max_held=2)
    np.testing.assert_array_equal(rel, jump)  # no previous tips: nothing to gate against
    rel, _ = gate_tips(jump, prev, 0, gate_px=0.0, max_held=2)
    np.testing.assert_array_equal(rel, jump)  # disabled


def test_base_on_tissue_is_not_on_the_tool():
    from flowkit.etl.stages.tracks2d import _on_tool

    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:] = (200, 80, 90)  # saturated tissue
    rgb[10:30, 10:30] = (150, 150, 150)  # grey metal the tool mask misses
    mine = np.zeros((H, W), bool)
    mine[10:30, 50:70] = True
    others = np.zeros((H, W), bool)
    cfg = TracksLkConfig()
    assert _on_tool(rgb, mine, others, np.array([60.0, 20.0]), cfg)  # on its mask
    assert _on_tool(rgb, mine, others, np.array([31.0, 20.0]), cfg)  # metal within 2 px
    assert not _on_tool(rgb, mine, others, np.array([40.0, 45.0]), cfg)  # tissue
    others[10:30, 10:30] = True
    assert not _on_tool(rgb, mine, others, np.array([20.0, 20.0]), cfg)  # another tool's metal
    assert _on_tool(rgb, mine, others, np.array([40.0, 45.0]), TracksLkConfig(base_on_tool_px=-1))


def test_closed_bar_axis_and_projection_onto_it():
    from flowkit.geometry.jaws import project_onto_line

    mask, _ = _tool(0.0)  # one bar from the base to the left, along v = 36
    det = detect_jaw_tips(mask, BASE, np.array([-1.0, 0.2]), length_px=L)
    assert det is not None and not det.open and det.bar_axis is not None
    p0, u = det.bar_axis
    assert abs(u[0]) > 0.99 and abs(p0[1] - BASE[1]) < 0.5  # horizontal, through the pivot's row
    drifted = BASE + np.array([1.0, -4.0])  # LK drifted 4 px across the jaw axis
    np.testing.assert_allclose(project_onto_line(drifted, p0, u, max_shift=6.0), BASE + [1.0, 0.0], atol=0.5)
    np.testing.assert_array_equal(project_onto_line(drifted, p0, u, max_shift=3.0), drifted)  # too far: kept
    mask_open, _ = _tool(25.0)
    assert detect_jaw_tips(mask_open, BASE, np.array([-1.0, 0.0]), length_px=L).bar_axis is None


def test_motion_gate_lets_an_opening_through_but_not_a_double_jump():
    from flowkit.etl.stages.tracks2d import gate_tips

    prev = np.array([[-20.0, 0.0], [-20.0, 0.0]])  # closed: both tips on one bar
    opening = np.array([[-19.0, 2.0], [-10.0, 17.0]])  # one tip stays, the other swings 20 px out
    rel, held = gate_tips(opening, prev, 0, gate_px=12.0, max_held=5)
    np.testing.assert_array_equal(rel, prev)  # the plain gate holds an opening jaw closed
    assert held == 1
    rel, held = gate_tips(opening, prev, 0, gate_px=12.0, max_held=5, accept_opening=True, open_min_px=6.0)
    np.testing.assert_array_equal(rel, opening)
    assert held == 0
    both_jump = np.array([[0.0, -20.0], [-10.0, 17.0]])  # neither tip stayed: a wrong lock, still gated
    rel, held = gate_tips(both_jump, prev, 0, gate_px=12.0, max_held=5, accept_opening=True, open_min_px=6.0)
    np.testing.assert_array_equal(rel, prev)
    assert held == 1
    narrow = np.array([[-20.0, 0.0], [-20.0, 13.0]])  # tips only 13 px apart < open_min_px: not an opening
    rel, _ = gate_tips(narrow, prev, 0, gate_px=12.0, max_held=5, accept_opening=True, open_min_px=14.0)
    np.testing.assert_array_equal(rel, prev)


def test_jaw_silhouette_does_not_flood_a_pale_object():
    """A pale (low-saturation) object touching the jaws joins the silhouette unless it is excluded."""
    from flowkit.etl.stages.tracks2d import _jaw_silhouette

    mask, _ = _tool(25.0)
    rgb = np.empty((H, W, 3), np.uint8)
    rgb[...] = (190, 60, 60)  # saturated tissue
    rgb[mask] = (140, 140, 140)  # grey metal
    obj = np.zeros((H, W), bool)
    obj[20:52, 10:40] = True  # a pale flap under the jaws' ends
    rgb[obj & ~mask] = (200, 180, 170)  # saturation ~38: "metal" to the colour test
    mine = np.zeros((H, W), bool)
    none = np.zeros((H, W), bool)
    flooded = _jaw_silhouette(rgb, mine, none, obj, BASE, L, TracksLkConfig(jaw_object_not_metal=False))
    clean = _jaw_silhouette(rgb, mine, none, obj, BASE, L, TracksLkConfig())
    assert (flooded & obj & ~mask).sum() > 100
    assert not (clean & obj & ~mask).any()
    assert (clean & mask).sum() >= 0.9 * (flooded & mask).sum()  # the tool itself is still there
    det = detect_jaw_tips(clean, BASE, np.array([-1.0, 0.0]), length_px=L)
    assert det is not None and det.open


def test_jaws_behind_a_wide_pale_object_fall_back_to_the_full_silhouette():
    """A pale object (a flap the jaws hold) lies between the clevis and the jaw ends. Without the object's
    wide parts the ends are cut off from the base and no tip is found; tracks2d then retries with them
    (the flap acting as body, the ends sticking out of it) and finds both tips."""
    from flowkit.etl.stages.tracks2d import _jaw_silhouette

    frames, truths = [], []
    for _ in range(3):
        f, truth, _ = _jaw_frame(25.0, 0.0)
        obj = np.zeros((H, W), np.uint8)
        obj[20:53, 46:58] = 1  # wide, across both branches' proximal halves; the tips (x ~ 38) stay outside
        img = f["left"]
        img[(obj > 0) & (img[..., 0] == 190)] = (200, 185, 180)  # pale, low saturation: "metal" by colour
        f["masks.object_mask"] = obj
        frames.append(f)
        truths.append(truth)
    tip_far = BASE + 30.0 * np.array([-1.0, 0.0])  # prompt length 30 px: L = 30, so the clevis rim (r = 5) is no tip
    sil = _jaw_silhouette(frames[1]["left"], frames[1]["masks.tool_mask"] > 0, np.zeros((H, W), bool),
                          frames[1]["masks.object_mask"] > 0, BASE, 30.0, TracksLkConfig())
    assert not sil[:, :44].any()  # the jaw ends are not connected to the base without the flap
    prompts = Prompts(
        object=ObjectPrompt(points=((10.0, 10.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=(tuple(tip_far), tuple(tip_far)), jaw_base=tuple(BASE)),),
    )
    queries = {"queries": {"queries_uv": np.array([[10.0, 10.0], [20.0, 60.0]])}}
    out = list(TracksLk(TracksLkConfig()).process_frames(make_ctx(3, prompts=prompts), queries, iter(frames)))
    for t in (1, 2):
        assert out[t]["tool_kp_visible"][0, :2].all()
        tips = out[t]["tool_kp_uv"][0, :2].astype(np.float64)
        err = np.linalg.norm(assign_tips(tips, truths[t]) - truths[t], axis=1)
        assert err.max() < 2.5, (t, err)
