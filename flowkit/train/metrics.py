"""Validation metrics of generated contact flow: ADE/FDE (mm), contact F1, grasp-point error (mm)."""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES: tuple[str, ...] = ("ade_mm", "fde_mm", "contact_f1", "grasp_error_mm")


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
        predicted contact and the query with the highest dataset contact, averaged.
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
    return {"ade_mm": ade, "fde_mm": fde, "contact_f1": f1, "grasp_error_mm": grasp}
