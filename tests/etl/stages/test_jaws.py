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
