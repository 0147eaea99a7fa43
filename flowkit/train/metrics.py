"""Validation metrics of generated contact flow: ADE/FDE (mm), contact F1, grasp-point error (mm).

:func:`contact_flow_metrics` scores predictions; :func:`baseline_metrics` scores the trivial predictors a
model has to beat on the same targets (zero motion, contact everywhere, a random query as grasp point), so
every validation row in ``metrics.csv`` says whether the model learned anything.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES: tuple[str, ...] = ("ade_mm", "fde_mm", "contact_f1", "grasp_error_mm", "grasp_error_median_mm")
BASELINE_NAMES: tuple[str, ...] = ("zero_ade_mm", "zero_fde_mm", "all_contact_f1", "random_grasp_error_mm")


def contact_flow_metrics(
    pred_flow: np.ndarray,
    pred_contact: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    queries: np.ndarray,
    *,
    contact_threshold: float = 0.5,
) -> dict[str, float]:
    """Metrics of predictions against dataset targets; NaN where a metric has nothing to average.

    Args:
        pred_flow: (M, K, H, 3) predicted displacements, metres.
        pred_contact: (M, K, H) predicted contact in [0, 1].
        target: (M, K, H, 4) dataset contact flow.
        valid: (M, K, H) contact_flow_valid.
        queries: (M, K, 3) query positions q_t, metres.

    Returns:
        ``ade_mm``: mean displacement error over valid (query, step) pairs; ``fde_mm``: the same at the last
        step H; ``contact_f1``: F1 of ``contact > threshold`` over valid pairs (NaN when neither side has a
        positive); ``grasp_error_mm``: for each (sample, step) whose dataset max contact over valid queries
        exceeds the threshold, the distance between the positions q_t of the query with the highest
        predicted contact and the query with the highest dataset contact, averaged;
        ``grasp_error_median_mm``: the median of the same distances (the paper reports medians).
    """
    v = np.asarray(valid) > 0
    err = np.linalg.norm(pred_flow - target[..., :3], axis=-1) * 1000.0  # (M, K, H) mm
    ade = float(err[v].mean()) if v.any() else math.nan
    vf = v[..., -1]
    fde = float(err[..., -1][vf].mean()) if vf.any() else math.nan
    gt_pos = target[..., 3] > contact_threshold
    pr_pos = pred_contact > contact_threshold
    tp = float((gt_pos & pr_pos & v).sum())
    fp = float((~gt_pos & pr_pos & v).sum())
    fn = float((gt_pos & ~pr_pos & v).sum())
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) > 0 else math.nan
    neg = -np.inf
    gt_c = np.where(v, target[..., 3], neg)  # (M, K, H)
    pr_c = np.where(v, pred_contact, neg)
    has = gt_c.max(axis=1) > contact_threshold  # (M, H)
    errs = []
    for m, h in zip(*np.nonzero(has)):
        i_gt, i_pr = int(gt_c[m, :, h].argmax()), int(pr_c[m, :, h].argmax())
        errs.append(float(np.linalg.norm(queries[m, i_gt] - queries[m, i_pr])) * 1000.0)
    grasp = float(np.mean(errs)) if errs else math.nan
    grasp_median = float(np.median(errs)) if errs else math.nan
    return {"ade_mm": ade, "fde_mm": fde, "contact_f1": f1, "grasp_error_mm": grasp,
            "grasp_error_median_mm": grasp_median}


def baseline_metrics(
    target: np.ndarray, valid: np.ndarray, queries: np.ndarray, *, contact_threshold: float = 0.5
) -> dict[str, float]:
    """The metrics of trivial predictors on the same targets (shapes as in :func:`contact_flow_metrics`).

    Returns:
        ``zero_ade_mm`` / ``zero_fde_mm``: ADE/FDE of predicting no motion; ``all_contact_f1``: contact F1
        of predicting contact everywhere (the best any constant achieves); ``random_grasp_error_mm``: the
        grasp-point error of a uniformly random valid query (expected distance to the dataset's grasp
        query per (sample, step), then the median, comparable to ``grasp_error_median_mm``).
    """
    m = contact_flow_metrics(
        np.zeros_like(target[..., :3]), np.ones_like(target[..., 3]), target, valid, queries,
        contact_threshold=contact_threshold,
    )
    v = np.asarray(valid) > 0
    gt_c = np.where(v, target[..., 3], -np.inf)
    has = gt_c.max(axis=1) > contact_threshold  # (M, H)
    errs = []
    for s, h in zip(*np.nonzero(has)):
        i_gt = int(gt_c[s, :, h].argmax())
        d = np.linalg.norm(queries[s] - queries[s, i_gt], axis=-1)[v[s, :, h]] * 1000.0
        errs.append(float(d.mean()))
    return {"zero_ade_mm": m["ade_mm"], "zero_fde_mm": m["fde_mm"], "all_contact_f1": m["contact_f1"],
            "random_grasp_error_mm": float(np.median(errs)) if errs else math.nan}
