"""Validation metrics against hand-computed values."""

import math

import numpy as np
import pytest

from flowkit.train.metrics import (
    QUERY_STATES,
    arc_distance_m,
    baseline_metrics,
    constant_velocity_flow,
    contact_flow_metrics,
    fit_circle,
    grasp_point_summary,
    holm,
    paired_comparison,
    query_states,
    select_grasp_points,
    split_flow_metrics,
    validation_metrics,
)


def test_metrics_known_answer():
    # M=1, K=2, H=2. Prediction off by 3 mm (q0) and 4 mm (q1) in x everywhere.
    target = np.zeros((1, 2, 2, 4), np.float32)
    target[0, 0, :, 3] = [0.9, 0.2]  # q0 in contact at step 1 only
    target[0, 1, :, 3] = [0.1, 0.7]  # q1 in contact at step 2
    pred_flow = np.zeros((1, 2, 2, 3), np.float32)
    pred_flow[0, 0, :, 0] = 0.003
    pred_flow[0, 1, :, 0] = 0.004
    pred_contact = np.array([[[0.8, 0.9], [0.3, 0.2]]], np.float32)  # q0 always predicted in contact
    valid = np.ones((1, 2, 2), np.float32)
    queries = np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]], np.float32)
    m = contact_flow_metrics(pred_flow, pred_contact, target, valid, queries)
    assert m["ade_mm"] == pytest.approx(3.5, rel=1e-5)
    assert m["fde_mm"] == pytest.approx(3.5, rel=1e-5)
    # positives: gt {(q0,h1), (q1,h2)}, pred {(q0,h1), (q0,h2)} -> tp 1, fp 1, fn 1 -> F1 = 0.5
    assert m["contact_f1"] == pytest.approx(0.5)
    # step 1: gt argmax q0, pred q0 -> 0 mm; step 2: gt q1, pred q0 -> 10 mm
    assert m["grasp_error_mm"] == pytest.approx(5.0, rel=1e-5)


def test_metrics_respect_validity_and_report_nan_when_empty():
    target = np.zeros((1, 2, 2, 4), np.float32)
    target[0, 1, 1, 3] = 1.0
    valid = np.array([[[1, 0], [1, 0]]], np.float32)  # the final step is invalid everywhere
    pred_flow = np.full((1, 2, 2, 3), 0.001, np.float32)
    pred_flow[0, :, 1] = 1.0  # huge error only where invalid
    m = contact_flow_metrics(pred_flow, np.zeros((1, 2, 2)), target, valid, np.zeros((1, 2, 3)))
    assert m["ade_mm"] == pytest.approx(math.sqrt(3.0), rel=1e-5)
    assert math.isnan(m["fde_mm"]) and math.isnan(m["contact_f1"]) and math.isnan(m["grasp_error_mm"])


def test_grasp_error_median_and_baselines_known_answer():
    # M=1, K=3 on a line (0, 10, 30 mm), H=2; the dataset's grasp query is q0 at both steps.
    target = np.zeros((1, 3, 2, 4), np.float32)
    target[0, 0, :, 3] = 1.0
    target[0, 1, :, 0] = 0.004  # q1 moves 4 mm in x at both steps
    valid = np.ones((1, 3, 2), np.float32)
    queries = np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.03, 0.0, 0.0]]], np.float32)
    pred_contact = np.array([[[0.9, 0.1], [0.1, 0.2], [0.0, 0.9]]], np.float32)  # step 1 right, step 2 q2
    m = contact_flow_metrics(np.zeros((1, 3, 2, 3)), pred_contact, target, valid, queries)
    assert m["grasp_error_mm"] == pytest.approx(15.0, rel=1e-5)  # mean of 0 and 30
    assert m["grasp_error_median_mm"] == pytest.approx(15.0, rel=1e-5)
    b = baseline_metrics(target, valid, queries)
    assert b["zero_ade_mm"] == pytest.approx(4.0 / 3.0, rel=1e-5) and b["zero_fde_mm"] == pytest.approx(4.0 / 3.0, rel=1e-5)
    assert b["all_contact_f1"] == pytest.approx(2 * 2 / (2 * 2 + 4))  # tp 2, fp 4
    assert b["random_grasp_error_mm"] == pytest.approx((0 + 10 + 30) / 3, rel=1e-5)
    # a random query ignores an invalid one
    valid[0, 2] = 0.0
    assert baseline_metrics(target, valid, queries)["random_grasp_error_mm"] == pytest.approx(5.0, rel=1e-5)


# --- split flow errors, minADE@k --------------------------------------------------------------------------


def _three_state_frame():
    """M=1 frame, K=3 queries, H=2, all valid: q0 moves 1 mm/frame in x (at t and later), q1 is still at t
    and moves 2 mm at step 2, q2 never moves."""
    q = np.zeros((1, 3, 3))
    q[0, 1, 0], q[0, 2, 0] = 0.05, 0.10
    q_prev = q.copy()
    q_prev[0, 0, 0] -= 0.001
    target = np.zeros((1, 3, 2, 4))
    target[0, 0, :, 0] = [0.001, 0.002]
    target[0, 1, 1, 0] = 0.002
    return q, q_prev, target, np.ones((1, 3, 2))


def test_query_states_and_constant_velocity_known_answer():
    q, q_prev, target, valid = _three_state_frame()
    assert query_states(q, q_prev, target, valid).tolist() == [[0, 1, 2]]
    assert QUERY_STATES[1] == "static_then_moving"
    # below the 1 mm "moves later" threshold q1 counts as static; an invalid step does not count either
    assert query_states(q, q_prev, target * 0.4, valid).tolist() == [[0, 2, 2]]
    valid2 = valid.copy()
    valid2[0, 1, 1] = 0
    assert query_states(q, q_prev, target, valid2).tolist() == [[0, 2, 2]]
    cv = constant_velocity_flow(q, q_prev, 2)
    np.testing.assert_allclose(cv[0, 0, :, 0], [0.001, 0.002])
    np.testing.assert_allclose(cv[0, 1:], 0.0)


def test_split_flow_metrics_min_ade_mean_of_samples_and_baselines():
    q, q_prev, target, valid = _three_state_frame()
    # two samples: sample A exact, sample B off by +4 mm in y everywhere.
    a = target[..., :3].copy()
    b = a.copy()
    b[..., 1] += 0.004
    m = split_flow_metrics(np.stack([a, b]), target, valid, q, q_prev)
    assert m["min_ade_mm"] == pytest.approx(0.0, abs=1e-9)  # the exact sample wins
    assert m["mean_sample_ade_mm"] == pytest.approx(2.0)  # (0 + 4) / 2
    assert m["moving_ade_mm"] == pytest.approx(2.0)  # mean prediction is 2 mm off everywhere
    # zero motion: q0 errors 1 and 2 mm; constant velocity is exact on q0
    assert m["moving_zero_ade_mm"] == pytest.approx(1.5) and m["moving_cv_ade_mm"] == pytest.approx(0.0)
    # q1: zero motion and constant velocity both predict rest: errors 0 and 2 mm
    assert m["static_then_moving_zero_ade_mm"] == pytest.approx(1.0)
    assert m["static_then_moving_cv_ade_mm"] == pytest.approx(1.0)
    assert m["static_zero_ade_mm"] == pytest.approx(0.0)
    for s in QUERY_STATES:
        assert m[f"{s}_share"] == pytest.approx(1 / 3)
    assert m["cv_ade_mm"] == pytest.approx(2.0 / 6)


def test_min_ade_is_per_frame_not_per_pair():
    # M=2 frames, K=2, H=1. Frame 0: sample A errs 0 / 2 mm (ADE 1), B 4 / 0 mm (ADE 2); frame 1 (one
    # valid pair): A 6 mm, B 0 mm. minADE keeps one sample per frame (A, then B): (1 * 2 + 0 * 1) / 3; a
    # per-pair minimum would give 0.
    target = np.zeros((2, 2, 1, 4))
    valid = np.array([[[1], [1]], [[1], [0]]], np.float64)
    q = np.zeros((2, 2, 3))
    a, b = np.zeros((2, 2, 1, 3)), np.zeros((2, 2, 1, 3))
    a[0, 1, 0, 0] = 0.002  # frame 0: A errs 0 / 2 mm  -> ADE 1
    b[0, 0, 0, 0] = 0.004  # frame 0: B errs 4 / 0 mm  -> ADE 2
    a[1, 0, 0, 0] = 0.006  # frame 1: A 6 mm, B 0 mm
    m = split_flow_metrics(np.stack([a, b]), target, valid, q, q)
    # frame 0 best is A (1 mm over 2 pairs), frame 1 best is B (0 mm over 1 pair): (1*2 + 0*1) / 3
    assert m["min_ade_mm"] == pytest.approx(2.0 / 3.0)
    assert m["mean_sample_ade_mm"] == pytest.approx(((0 + 2 + 6) / 3 + (4 + 0 + 0) / 3) / 2)
    # everything is static here
    assert m["static_share"] == pytest.approx(1.0) and math.isnan(m["moving_min_ade_mm"])
    assert m["moving_share"] == 0.0


def test_calibrated_samples_beat_averaged_prediction_on_min_ade():
    # A bimodal future: the query either stays or moves 10 mm; two samples, one of each mode. The mean
    # prediction is 5 mm off; minADE@2 sees the right mode.
    target = np.zeros((1, 1, 1, 4))
    target[0, 0, 0, 0] = 0.010
    stay, move = np.zeros((1, 1, 1, 3)), np.zeros((1, 1, 1, 3))
    move[..., 0] = 0.010
    q = np.zeros((1, 1, 3))
    flows = np.stack([stay, move])
    v = validation_metrics(flows, np.zeros((2, 1, 1, 1)), target, np.ones((1, 1, 1)), q, q)
    assert v["ade_mm"] == pytest.approx(5.0) and v["min_ade_mm"] == pytest.approx(0.0)
    assert v["mean_sample_ade_mm"] == pytest.approx(5.0) and v["sample_ade_mm"] == pytest.approx(10.0)
    assert v["zero_ade_mm"] == pytest.approx(10.0)


# --- grasp points ------------------------------------------------------------------------------------------


def test_arc_distance_on_a_known_circular_arc():
    # A 3/8 needle (135 deg) of radius 12 mm, tilted out of the xy plane and shifted.
    r, centre = 0.012, np.array([0.01, -0.02, 0.03])
    tilt = np.array([[1, 0, 0], [0, np.cos(0.5), -np.sin(0.5)], [0, np.sin(0.5), np.cos(0.5)]])
    ang = np.linspace(0.0, np.radians(135), 60)
    pts = (np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], 1) @ tilt.T) + centre
    c, n, radius = fit_circle(pts)
    np.testing.assert_allclose(c, centre, atol=1e-9)
    assert radius == pytest.approx(r, rel=1e-9)
    a, b = pts[0], pts[-1]  # the two ends: 135 deg apart
    assert arc_distance_m(a, b, c, n, radius) == pytest.approx(r * np.radians(135), rel=1e-9)
    assert arc_distance_m(a, b, c, n, radius) > np.linalg.norm(a - b)  # longer than the chord
    # a point off the wire (1 mm outwards and 0.5 mm off the plane) projects onto the same arc position
    off = centre + (np.array([np.cos(1.0), np.sin(1.0), 0]) * (r + 0.001) + np.array([0, 0, 0.0005])) @ tilt.T
    assert arc_distance_m(off, a, c, n, radius) == pytest.approx(r * 1.0, rel=1e-9)


def test_select_grasp_points_surgflow_max_flow_random():
    # K=8 queries on a line 0..70 mm in x; H=2; one NaN (padded) query.
    q = np.zeros((8, 3))
    q[:, 0] = np.arange(8) * 0.01
    q[7] = np.nan
    contact = np.zeros((8, 2))
    contact[2, 1] = 0.9  # SurgFlow: the highest contact over the horizon
    contact[7, :] = 1.0  # never chosen: padded
    flow = np.zeros((8, 2, 3))
    flow[:, -1, 2] = [0.0, 0.001, 0.002, 0.003, 0.004, 0.005, 0.006, 0.1]  # largest at the far end
    np.testing.assert_allclose(select_grasp_points("surgflow", q, flow, contact), [[0.02, 0, 0]])
    # Max Flow: the mean of the top-5 by |flow_H| among usable queries: x = 20..60 mm -> 40 mm
    np.testing.assert_allclose(select_grasp_points("max_flow", q, flow, contact), [[0.04, 0, 0]])
    np.testing.assert_allclose(select_grasp_points("max_flow", q, flow, contact, top_k=1), [[0.06, 0, 0]])
    r1 = select_grasp_points("random", q, flow, contact, rng=np.random.default_rng(0))
    r2 = select_grasp_points("random", q, flow, contact, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(r1, r2)
    assert np.isfinite(r1).all() and r1.shape == (1, 3)
    # two contacts: strong contact at both ends -> one point in each group
    contact2 = np.zeros((8, 2))
    contact2[0, 0], contact2[1, 0], contact2[6, 0] = 0.8, 0.5, 0.7
    two = select_grasp_points("surgflow", q, flow, contact2, n_points=2)
    np.testing.assert_allclose(sorted(two[:, 0]), [0.0, 0.06])


def test_holm_and_paired_comparison():
    np.testing.assert_allclose(holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    np.testing.assert_allclose(holm([0.5, np.nan]), [0.5, np.nan])
    ours = np.array([1.0, 2.0, 1.5, 0.5, 1.0, 2.5, 1.2, 0.8])
    worse = ours + np.array([3.0, 2.0, 4.0, 1.0, 2.5, 3.5, 2.0, 1.5])
    c = paired_comparison(ours, worse, seed=0)
    assert c["delta_median_mm"] == pytest.approx(2.25)
    assert c["p"] == pytest.approx(1 / 256)  # all 8 differences positive: exact one-sided p = 2^-8
    assert 0 < c["ci_low_mm"] <= 2.25 <= c["ci_high_mm"]
    assert paired_comparison(ours, worse, seed=0) == c  # seeded
    # a baseline that is better gives a large p
    assert paired_comparison(worse, ours)["p"] > 0.9
    s = grasp_point_summary({"surgflow": ours, "random": worse, "max_flow": worse - 0.1},
                            np.array(["a"] * 4 + ["b"] * 4))
    assert s["n"] == {"a": 4, "b": 4, "all": 8}
    assert s["median_iqr_mm"]["surgflow"]["all"][0] == pytest.approx(np.median(ours))
    assert s["comparisons"]["all"]["random"]["p_holm"] == pytest.approx(2 / 256)  # both p = 2^-8, Holm


def test_contact_is_scored_where_contact_is_valid_even_when_the_flow_is_not():
    # q1 is hidden (no flow target) but held by Eq. 4: contact 1 at both steps, flow invalid, contact valid.
    target = np.zeros((1, 2, 2, 4), np.float32)
    target[0, 1, :, 3] = 1.0
    valid = np.array([[[1, 1], [0, 0]]], np.float32)
    contact_valid = np.ones((1, 2, 2), np.float32)
    queries = np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]], np.float32)
    pred_contact = np.array([[[0.0, 0.0], [0.9, 0.9]]], np.float32)  # right on the hidden query
    flow = np.zeros((1, 2, 2, 3), np.float32)
    old = contact_flow_metrics(flow, pred_contact, target, valid, queries)
    assert math.isnan(old["contact_f1"])  # scored on the flow mask, the held contact is invisible
    m = contact_flow_metrics(flow, pred_contact, target, valid, queries, contact_valid=contact_valid)
    assert m["contact_f1"] == pytest.approx(1.0) and m["grasp_error_mm"] == pytest.approx(0.0)
    assert m["ade_mm"] == pytest.approx(0.0)  # flow still only where the flow is valid
    b = baseline_metrics(target, valid, queries, contact_valid=contact_valid)
    assert b["all_contact_f1"] == pytest.approx(2 * 2 / (2 * 2 + 2))  # tp 2, fp 2 (q0 at both steps)
    assert b["random_grasp_error_mm"] == pytest.approx(5.0, rel=1e-5)  # mean over q0 (10 mm) and q1 (0)
