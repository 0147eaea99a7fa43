"""Validation metrics against hand-computed values."""

import math

import numpy as np
import pytest

from flowkit.train.metrics import baseline_metrics, contact_flow_metrics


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
