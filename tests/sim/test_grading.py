"""The two contact grades (flowkit.sim.grading) on hand-made sequences with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flowkit.etl.stages.contact import ContactFilteredConfig
from flowkit.sim.grading import (
    ContactGrade,
    attach_queries,
    engaged_queries,
    grade_contact,
    grasp_point_errors_m,
    true_input_contact,
)

T = 8


def _grid_tracks(shift_per_frame_m=(0.001, 0.0, 0.0)) -> np.ndarray:
    """(T, 25, 3) a 5 x 5 grid with 2 mm spacing in z = 0, translating by ``shift_per_frame_m`` each frame."""
    g = np.stack(np.meshgrid(np.arange(5) * 0.002, np.arange(5) * 0.002, indexing="ij"), -1).reshape(-1, 2)
    base = np.concatenate([g, np.zeros((25, 1))], axis=1)
    return base[None] + np.arange(T)[:, None, None] * np.asarray(shift_per_frame_m)[None, None]


def test_attach_queries_moves_rigidly_and_votes_visibility() -> None:
    tracks = _grid_tracks()
    vis = np.ones(tracks.shape[:2], bool)
    vis[5:, :] = False  # the whole object hidden from frame 5 on
    # Query 0 on a grid point, seen from frame 0; query 1 between four points, first covered at frame 2 and
    # 0.5 mm above the surface there; query 2 never covered.
    q = np.full((T, 3, 3), np.nan)
    cov = np.zeros((T, 3), bool)
    q[:, 0] = tracks[:, 12] + [0.0001, 0, 0]
    cov[:, 0] = True
    q[2:, 1] = tracks[2:, 6] + [0.001, 0.001, 0.0005]
    cov[2:, 1] = True
    tq = attach_queries(q, cov, tracks, vis, k=4)
    assert list(tq.attached) == [True, True, False]
    # Rigid motion: the true position moves exactly by the translation, from its attachment.
    disp = tq.position_world_m[:, :2] - tq.position_world_m[:1, :2]
    np.testing.assert_allclose(disp, np.arange(T)[:, None, None] * np.array([0.001, 0, 0]) * np.ones((1, 2, 1)),
                               atol=1e-12)
    # Query 1 sits at the centre of four equidistant points: weights 1/4 each, position their centroid.
    np.testing.assert_allclose(tq.weights[1], 0.25, atol=1e-9)
    np.testing.assert_allclose(tq.position_world_m[2, 1], tracks[2, 6] + [0.001, 0.001, 0], atol=1e-12)
    assert tq.offset_m[1] == pytest.approx(math.sqrt(0.001**2 * 2 + 0.0005**2))
    assert tq.visible[:5, :2].all() and not tq.visible[5:].any()
    assert np.isnan(tq.position_world_m[:, 2]).all() and not tq.visible[:, 2].any()


def test_true_input_contact_is_eq3_eq4_by_hand() -> None:
    cfg = ContactFilteredConfig()  # d_prox 5 mm, lambda 2 mm, alpha 0.3, gamma 0.8
    tracks = _grid_tracks((0.0, 0.0, 0.0))
    vis = np.ones(tracks.shape[:2], bool)
    # Two queries at the centres of the first and the last grid cell, (1, 1) and (7, 7) mm: four equidistant
    # support points each, so their true positions are exactly the cell centres.
    q = np.stack([tracks[:, [0, 1, 5, 6]].mean(1), tracks[:, [18, 19, 23, 24]].mean(1)], axis=1)  # (T, 2, 3)
    cov = np.ones((T, 2), bool)
    tq = attach_queries(q, cov, tracks, vis)
    # One tool, jaw keypoints such that the grasp centre (halfway pivot - tips midpoint) is at the first query;
    # the other is |(6, 6) mm| = 8.49 mm away: evidence exp(-(8.49 - 5) / 2).
    centre = q[0, 0]
    jaw = np.zeros((T, 1, 3, 3))
    jaw[:, 0, 0] = centre + [0.001, 0.0005, 0]
    jaw[:, 0, 1] = centre + [0.001, -0.0005, 0]
    jaw[:, 0, 2] = centre + [-0.001, 0, 0]
    closed = np.zeros((T, 1), bool)
    closed[3:6] = True  # closes at 3, opens at 6
    c = true_input_contact(tq, jaw, closed, cfg)
    e_far = math.exp(-(math.hypot(0.006, 0.006) - 0.005) / 0.002)
    a, g = cfg.alpha, cfg.gamma
    near, far = [0.0] * T, [0.0] * T
    for t in range(1, T):
        if closed[t, 0]:
            near[t] = (1 - a) * near[t - 1] + a * 1.0
            far[t] = (1 - a) * far[t - 1] + a * e_far
        else:
            near[t], far[t] = g * near[t - 1], g * far[t - 1]
    np.testing.assert_allclose(c[:, 0], near, atol=1e-12)
    np.testing.assert_allclose(c[:, 1], far, atol=1e-12)
    assert c[5, 0] == pytest.approx(1 - 0.7**3)  # 0.657: three closed frames


def test_engaged_queries_rigid_bar_and_soft_support() -> None:
    tracks = _grid_tracks((0.0, 0.0, 0.0))
    vis = np.ones(tracks.shape[:2], bool)
    # Queries at grid points (0, 0), (2, 2) mm -> index 6, (0, 6) mm -> index 3.
    idx = [0, 6, 3]
    q = tracks[:, idx].copy()
    tq = attach_queries(q, np.ones((T, 3), bool), tracks, vis, k=1)
    # Jaw bar along x from the pivot at (-2, 0) mm to the tips' midpoint at (4, 0) mm, held frames 2-4.
    jaw = np.zeros((T, 1, 3, 3))
    jaw[:, 0, 0] = [0.004, 0.0005, 0]
    jaw[:, 0, 1] = [0.004, -0.0005, 0]
    jaw[:, 0, 2] = [-0.002, 0, 0]
    gtc = np.zeros((T, 25, 1), bool)
    gtc[2:5, 0, 0] = True  # the simulator marks point 0 while holding
    rigid = engaged_queries(tq, gtc, jaw, rigid=True)
    # (0,0): on the bar; (2,2) mm: 2 mm from it (<= 3 mm); (0,6) mm: 6 mm away. Only while held.
    assert rigid[2:5].tolist() == [[True, True, False]] * 3
    assert not rigid[:2].any() and not rigid[5:].any()
    assert engaged_queries(tq, gtc, jaw, rigid=True, bar_radius_m=0.0015)[2].tolist() == [True, False, False]
    # Soft: engaged where the query's support lies on marked nodes (k=1: its own node).
    soft = engaged_queries(tq, gtc, jaw, rigid=False)
    assert soft[2:5].tolist() == [[True, False, False]] * 3 and not soft[:2].any()


def test_grade_contact_counts_and_error() -> None:
    c = np.array([[0.9, 0.2, 0.6, 0.1]])
    ref = np.array([[1.0, 0.0, 0.3, 0.7]])
    g = grade_contact(c, ref, np.ones_like(c, bool))
    assert (g.tp, g.fp, g.fn, g.samples) == (1, 1, 1, 4)
    assert g.mean_abs_error == pytest.approx((0.1 + 0.2 + 0.3 + 0.6) / 4)
    assert g.f1 == pytest.approx(0.5)
    lab = np.array([[True, False, False, True]])
    scored = np.array([[True, True, True, False]])  # the last sample is not covered: not scored
    g2 = grade_contact(c, lab, scored)
    assert (g2.tp, g2.fp, g2.fn, g2.samples) == (1, 1, 0, 3)
    pooled = g + g2
    assert (pooled.tp, pooled.fp, pooled.fn, pooled.samples) == (2, 2, 1, 7)
    assert math.isnan(ContactGrade().f1)  # nothing to score: no F1, not a perfect one


def test_grasp_point_error_along_the_arc() -> None:
    # A needle: points on a circle of radius 10 mm over 0-150 deg; the true grasp at 60 deg.
    r = 0.01
    ang = np.deg2rad(np.linspace(0, 150, 31))
    pts = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], 1)
    tracks = np.repeat(pts[None], T, axis=0)
    q = tracks[:, [10, 20]]  # queries at 50 and 100 deg
    cov = np.ones((T, 2), bool)
    gtc = np.zeros((T, 31, 1), bool)
    gtc[3:, 12, 0] = True  # onset at 3
    contact = np.zeros((T, 2))
    contact[3:, 1] = 0.8  # the query at 100 deg lights up
    gp = {"psm1": (r * np.cos(np.deg2rad(60)), r * np.sin(np.deg2rad(60)), 0.0)}
    e_arc = grasp_point_errors_m(q, cov, contact, gtc, gp, tracks, arc=True)
    assert e_arc == [pytest.approx(r * np.deg2rad(40), rel=1e-6)]
    e_chord = grasp_point_errors_m(q, cov, contact, gtc, gp, tracks, arc=False)
    assert e_chord == [pytest.approx(2 * r * math.sin(np.deg2rad(20)), rel=1e-6)]
    # A plateau of equal rises (Eq. (3) within d_prox): the middle one of queries at 50, 100 and 150 deg.
    q3 = tracks[:, [10, 20, 30]]
    c3 = np.zeros((T, 3))
    c3[3:] = 0.8
    e_mid = grasp_point_errors_m(q3, np.ones((T, 3), bool), c3, gtc, gp, tracks, arc=True)
    assert e_mid == [pytest.approx(r * np.deg2rad(40), rel=1e-6)]
    # No contact rises after the onset: a miss (inf), not a silent zero.
    assert grasp_point_errors_m(q, cov, np.zeros((T, 2)), gtc, gp, tracks, arc=True) == [math.inf]
    # An arm that never grasps is not scored.
    assert grasp_point_errors_m(q, cov, contact, np.zeros_like(gtc), gp, tracks, arc=True) == []


def test_simultaneous_grasps_split_the_queries_between_the_arms() -> None:
    # Two regions 40 mm apart grasped at the same frame (bimanual_reveal): the extracted contact is a maximum
    # over tools, so both rise together; each arm is scored on the region nearer its own true grasp point.
    pts = np.array([[0.0, 0, 0], [0.001, 0, 0], [0.040, 0, 0], [0.041, 0, 0]])
    tracks = np.repeat(pts[None], T, axis=0)
    q = tracks.copy()
    cov = np.ones((T, 4), bool)
    gtc = np.zeros((T, 4, 2), bool)
    gtc[3:, 0, 0] = True
    gtc[3:, 2, 1] = True
    contact = np.zeros((T, 4))
    contact[3:, 1] = 0.9  # the first arm's region
    contact[3:, 3] = 0.8  # the second arm's region (a smaller rise: without the split, both arms pick query 1)
    gp = {"psm1": (0.0, 0.0, 0.0), "psm2": (0.040, 0.0, 0.0)}
    e = grasp_point_errors_m(q, cov, contact, gtc, gp, tracks, arc=False)
    assert e == [pytest.approx(0.001), pytest.approx(0.001)]
    # Sequential grasps (the second 10 frames later, beyond the window) are not split: the rise tells them apart.
    gtc2 = np.zeros((20, 4, 2), bool)
    gtc2[3:, 0, 0] = True
    gtc2[18:, 2, 1] = True
    c2 = np.zeros((20, 4))
    c2[3:, 1] = 0.9
    c2[18:, 3] = 0.8
    tr2 = np.repeat(pts[None], 20, axis=0)
    e2 = grasp_point_errors_m(tr2, np.ones((20, 4), bool), c2, gtc2, gp, tr2, arc=False)
    assert e2 == [pytest.approx(0.001), pytest.approx(0.001)]
