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
    contact_valid: np.ndarray | None = None,
) -> dict[str, float]:
    """Metrics of predictions against dataset targets; NaN where a metric has nothing to average.

    Args:
        pred_flow: (M, K, H, 3) predicted displacements, metres.
        pred_contact: (M, K, H) predicted contact in [0, 1].
        target: (M, K, H, 4) dataset contact flow.
        valid: (M, K, H) contact_flow_valid.
        queries: (M, K, 3) query positions q_t, metres.
        contact_valid: (M, K, H) contact_flow_contact_valid, where contact is scored (it keeps hidden
            queries that Eq. 4 holds); None: ``valid``.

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
    cv = v if contact_valid is None else np.asarray(contact_valid) > 0
    gt_pos = target[..., 3] > contact_threshold
    pr_pos = pred_contact > contact_threshold
    tp = float((gt_pos & pr_pos & cv).sum())
    fp = float((~gt_pos & pr_pos & cv).sum())
    fn = float((gt_pos & ~pr_pos & cv).sum())
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) > 0 else math.nan
    neg = -np.inf
    gt_c = np.where(cv, target[..., 3], neg)  # (M, K, H)
    pr_c = np.where(cv, pred_contact, neg)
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
    target: np.ndarray, valid: np.ndarray, queries: np.ndarray, *, contact_threshold: float = 0.5,
    contact_valid: np.ndarray | None = None,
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
        contact_threshold=contact_threshold, contact_valid=contact_valid,
    )
    v = np.asarray(valid if contact_valid is None else contact_valid) > 0
    gt_c = np.where(v, target[..., 3], -np.inf)
    has = gt_c.max(axis=1) > contact_threshold  # (M, H)
    errs = []
    for s, h in zip(*np.nonzero(has)):
        i_gt = int(gt_c[s, :, h].argmax())
        d = np.linalg.norm(queries[s] - queries[s, i_gt], axis=-1)[v[s, :, h]] * 1000.0
        errs.append(float(d.mean()))
    return {"zero_ade_mm": m["ade_mm"], "zero_fde_mm": m["fde_mm"], "all_contact_f1": m["contact_f1"],
            "random_grasp_error_mm": float(np.median(errs)) if errs else math.nan}


# --- flow errors split by what the query is doing -------------------------------------------------------

#: Query states at frame t (:func:`query_states`), in report order.
QUERY_STATES: tuple[str, ...] = ("moving", "static_then_moving", "static")
#: A query moves at t when |q_t - q_{t-1}| exceeds this (0.5 mm per frame, above the extraction's
#: frame-to-frame track jitter on the simulator recordings and below the slowest carried object).
MOVING_STEP_M = 0.0005
#: A query not moving at t "moves later" when some valid target |q_{t+h} - q_t| exceeds this (1 mm).
MOVING_LATER_M = 0.001
#: Per-split figures (each prefixed ``<state>_``, see :func:`split_flow_metrics`).
SPLIT_FIGURES: tuple[str, ...] = (
    "mean_sample_ade_mm", "min_ade_mm", "ade_mm", "zero_ade_mm", "cv_ade_mm", "share",
)
#: Every key :func:`split_flow_metrics` returns: the figures over all targets, then per state.
SPLIT_METRIC_NAMES: tuple[str, ...] = (
    "mean_sample_ade_mm", "min_ade_mm", "cv_ade_mm",
    *(f"{s}_{f}" for s in QUERY_STATES for f in SPLIT_FIGURES),
)


def query_states(
    queries_m: np.ndarray,
    queries_prev_m: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    *,
    moving_step_m: float = MOVING_STEP_M,
    moving_later_m: float = MOVING_LATER_M,
) -> np.ndarray:
    """What each query is doing at t, from the target's own displacements: index into :data:`QUERY_STATES`.

    Args:
        queries_m: (M, K, 3) q_t, metres, object frame.
        queries_prev_m: (M, K, 3) q_{t-1} (q_t itself at an episode's first frame).
        target: (M, K, H, 4) dataset contact flow (displacement q_{t+h} - q_t in metres, contact).
        valid: (M, K, H) contact_flow_valid.

    Returns:
        (M, K) int64: 0 ``moving`` (|q_t - q_{t-1}| > ``moving_step_m``), 1 ``static_then_moving`` (not
        moving at t but some valid |flow_h| > ``moving_later_m``), 2 ``static`` (the rest, including
        queries whose position at t or t-1 is not finite).
    """
    step = np.linalg.norm(np.asarray(queries_m, np.float64) - np.asarray(queries_prev_m, np.float64), axis=-1)
    moving = np.nan_to_num(step, nan=0.0) > moving_step_m
    mag = np.linalg.norm(np.asarray(target, np.float64)[..., :3], axis=-1)
    later = ((np.nan_to_num(mag, nan=0.0) > moving_later_m) & (np.asarray(valid) > 0)).any(axis=-1)
    return np.where(moving, 0, np.where(later, 1, 2)).astype(np.int64)


def constant_velocity_flow(queries_m: np.ndarray, queries_prev_m: np.ndarray, horizon: int) -> np.ndarray:
    """The constant-velocity baseline: flow_h = h (q_t - q_{t-1}) for h = 1..H.

    Args:
        queries_m, queries_prev_m: (M, K, 3) q_t and q_{t-1}, metres (non-finite rows predict no motion).

    Returns:
        (M, K, H, 3) float64 displacements, metres.
    """
    v = np.nan_to_num(np.asarray(queries_m, np.float64) - np.asarray(queries_prev_m, np.float64), nan=0.0)
    h = np.arange(1, horizon + 1, dtype=np.float64)
    return v[:, :, None, :] * h[None, None, :, None]


def _masked_mean(err: np.ndarray, mask: np.ndarray) -> float:
    return float(err[mask].mean()) if mask.any() else math.nan


def split_flow_metrics(
    sample_flows: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    queries_m: np.ndarray,
    queries_prev_m: np.ndarray,
    *,
    moving_step_m: float = MOVING_STEP_M,
    moving_later_m: float = MOVING_LATER_M,
) -> dict[str, float]:
    """Flow errors of k samples per validation state, overall and split by :func:`query_states`.

    All ADEs pool the valid (query, step) pairs of the split. Three figures of the model, because the
    averaged prediction alone rewards a collapsed model and penalises a calibrated one where the future
    is uncertain, and a single sample the other way round:

    - ``mean_sample_ade_mm``: the ADE of each sample, averaged over the k samples;
    - ``min_ade_mm`` (minADE@k): per validation state (frame m), the ADE over its pairs in the split of
      each sample, the smallest of the k, then averaged over frames weighted by their number of pairs
      (so it never exceeds ``mean_sample_ade_mm`` and equals it for k = 1);
    - ``ade_mm``: the ADE of the mean of the k samples (per split only; the overall one is
      :func:`contact_flow_metrics`'s ``ade_mm``).

    Beside them the baselines on the same pairs: ``zero_ade_mm`` (no motion) and ``cv_ade_mm`` (constant
    velocity, :func:`constant_velocity_flow`), and ``share``, the fraction of all valid pairs in the split.

    Args:
        sample_flows: (S, M, K, H, 3) k = S sampled displacements, metres.
        target: (M, K, H, 4) dataset contact flow (finite where ``valid``).
        valid: (M, K, H) contact_flow_valid.
        queries_m, queries_prev_m: (M, K, 3) q_t and q_{t-1}, metres.

    Returns:
        The keys of :data:`SPLIT_METRIC_NAMES`; NaN where a split has no valid pair.
    """
    sample_flows = np.asarray(sample_flows, np.float64)
    v = np.asarray(valid) > 0
    tgt = np.asarray(target, np.float64)[..., :3]
    err = np.linalg.norm(sample_flows - tgt[None], axis=-1) * 1000.0  # (S, M, K, H) mm
    err_mean = np.linalg.norm(sample_flows.mean(0) - tgt, axis=-1) * 1000.0
    err_zero = np.linalg.norm(tgt, axis=-1) * 1000.0
    cv = constant_velocity_flow(queries_m, queries_prev_m, tgt.shape[2])
    err_cv = np.linalg.norm(cv - tgt, axis=-1) * 1000.0
    states = query_states(queries_m, queries_prev_m, target, valid, moving_step_m=moving_step_m,
                          moving_later_m=moving_later_m)
    n_all = int(v.sum())

    def figures(mask: np.ndarray) -> dict[str, float]:
        n_m = mask.sum(axis=(1, 2))  # (M,) pairs per frame
        if n_m.sum() == 0:
            nan = math.nan
            return {"mean_sample_ade_mm": nan, "min_ade_mm": nan, "ade_mm": nan, "zero_ade_mm": nan,
                    "cv_ade_mm": nan, "share": 0.0 if n_all else nan}
        per_frame = (err * mask[None]).sum(axis=(2, 3)) / np.maximum(n_m, 1)[None]  # (S, M)
        keep = n_m > 0
        min_ade = float((per_frame[:, keep].min(axis=0) * n_m[keep]).sum() / n_m[keep].sum())
        return {
            "mean_sample_ade_mm": float(np.mean([err[s][mask].mean() for s in range(err.shape[0])])),
            "min_ade_mm": min_ade,
            "ade_mm": _masked_mean(err_mean, mask),
            "zero_ade_mm": _masked_mean(err_zero, mask),
            "cv_ade_mm": _masked_mean(err_cv, mask),
            "share": float(mask.sum()) / n_all if n_all else math.nan,
        }

    overall = figures(v)
    out = {"mean_sample_ade_mm": overall["mean_sample_ade_mm"], "min_ade_mm": overall["min_ade_mm"],
           "cv_ade_mm": overall["cv_ade_mm"]}
    for i, name in enumerate(QUERY_STATES):
        for k, val in figures(v & (states == i)[:, :, None]).items():
            out[f"{name}_{k}"] = val
    return out


# --- grasp points at decision states (paper, "Grasp point accuracy") ------------------------------------

#: Grasp-selection methods compared at decision states, SurgFlow first.
GRASP_METHODS: tuple[str, ...] = ("surgflow", "random", "max_flow")
#: Max Flow averages the positions of this many queries of largest predicted |flow| at the last step
#: (FlowBot3D as the paper applies it; the paper does not give k).
MAX_FLOW_TOP_K = 5


def fit_circle(points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares circle through 3D points near a planar arc (a needle's centreline or surface samples).

    The plane is the points' best-fit plane (SVD); the circle is the algebraic (Kasa) fit in that plane.

    Args:
        points_m: (P, 3) points, metres, any frame; non-finite rows are ignored; P >= 3, not collinear.

    Returns:
        centre (3,), unit plane normal (3,) and radius (metres), in the points' frame.
    """
    p = np.asarray(points_m, np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 3:
        raise ValueError(f"fit_circle needs at least 3 finite points, got {len(p)}")
    mean = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - mean)
    e1, e2, normal = vt[0], vt[1], vt[2]
    x, y = (p - mean) @ e1, (p - mean) @ e2
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    (a, b, c), *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    cx, cy = a / 2.0, b / 2.0
    radius = float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))
    return mean + cx * e1 + cy * e2, normal, radius


def arc_distance_m(a_m: np.ndarray, b_m: np.ndarray, centre_m: np.ndarray, normal: np.ndarray, radius_m: float) -> float:
    """Distance along a circular arc between the projections of two points onto it (needles, paper).

    Each point is projected onto the arc's plane and then radially onto the circle; the distance is
    ``radius * angle`` between the projections (angle in [0, pi]: a surgical needle spans < 180 deg, so
    the shorter way round is the way along the needle).

    Args:
        a_m, b_m: (3,) points, metres, in the frame of ``centre_m``.
        centre_m, normal, radius_m: the circle (:func:`fit_circle`).
    """
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)

    def direction(x):
        d = np.asarray(x, np.float64) - centre_m
        d = d - (d @ n) * n
        norm = np.linalg.norm(d)
        return d / norm if norm > 0 else d

    da, db = direction(a_m), direction(b_m)
    # atan2(|a x b|, a . b): accurate at small angles, where acos of the dot product is not
    return float(radius_m * math.atan2(float(np.linalg.norm(np.cross(da, db))), float(da @ db)))


def _usable(queries_m: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.isfinite(queries_m).all(axis=1))


def _two_groups(points: np.ndarray, scores: np.ndarray) -> list[np.ndarray]:
    """Split top-ranked candidates into two spatial groups (2-means, seeded by the strongest candidate
    and the candidate farthest from it); returns index arrays into ``points``, strongest group first."""
    first = int(np.argmax(scores))
    second = int(np.argmax(np.linalg.norm(points - points[first], axis=1)))
    centres = points[[first, second]]
    label = np.zeros(len(points), np.int64)
    for _ in range(10):
        label = np.linalg.norm(points[:, None] - centres[None], axis=-1).argmin(axis=1)
        new = np.stack([points[label == g].mean(0) if (label == g).any() else centres[g] for g in (0, 1)])
        if np.allclose(new, centres):
            break
        centres = new
    groups = [np.flatnonzero(label == g) for g in (0, 1)]
    groups = [g for g in groups if len(g)]
    return sorted(groups, key=lambda g: -float(scores[g].max()))


def select_grasp_points(
    method: str,
    queries_m: np.ndarray,
    flow_m: np.ndarray,
    contact: np.ndarray,
    *,
    n_points: int = 1,
    rng: np.random.Generator | None = None,
    top_k: int = MAX_FLOW_TOP_K,
) -> np.ndarray:
    """Grasp points of one decision state by one of :data:`GRASP_METHODS` (paper, "Grasp point accuracy").

    - ``surgflow``: the query with the highest predicted contact (max over the horizon);
    - ``max_flow``: the mean position of the ``top_k`` queries of largest predicted |flow| at step H;
    - ``random``: a uniformly random usable query (``rng``).

    With ``n_points = 2`` (bimanual_reveal) the top-ranked queries (a quarter of the usable ones, at least
    2 ``top_k``) are split into two spatial groups and the rule is applied in each ("cluster top-ranked
    queries into two groups and keep the strongest in each"); ``random`` draws two distinct queries.
    Queries with a non-finite position (padding) are never chosen.

    Args:
        queries_m: (K, 3) q_t, metres, object frame.  flow_m: (K, H, 3) predicted displacements, metres.
        contact: (K, H) predicted contact in [0, 1].

    Returns:
        (n, 3) grasp points, metres, object frame (n <= n_points; 0 rows when no query is usable).
    """
    idx = _usable(queries_m)
    if len(idx) == 0:
        return np.zeros((0, 3))
    q = np.asarray(queries_m, np.float64)[idx]
    if method == "random":
        if rng is None:
            raise ValueError("select_grasp_points('random') needs rng (a seeded numpy Generator)")
        return q[rng.choice(len(q), size=min(n_points, len(q)), replace=False)]
    if method == "surgflow":
        score = np.nan_to_num(np.asarray(contact, np.float64)[idx].max(axis=1), nan=-np.inf)
    elif method == "max_flow":
        score = np.nan_to_num(np.linalg.norm(np.asarray(flow_m, np.float64)[idx, -1], axis=-1), nan=-np.inf)
    else:
        raise ValueError(f"unknown grasp method {method!r}; use one of {GRASP_METHODS}")

    def pick(sub: np.ndarray) -> np.ndarray:
        if method == "surgflow":
            return q[sub[int(np.argmax(score[sub]))]]
        top = sub[np.argsort(-score[sub], kind="stable")[:top_k]]
        return q[top].mean(axis=0)

    if n_points == 1 or len(q) < 2:
        return pick(np.arange(len(q)))[None]
    n_top = min(len(q), max(2 * top_k, len(q) // 4))
    ranked = np.argsort(-score, kind="stable")[:n_top]
    groups = _two_groups(q[ranked], score[ranked])
    return np.stack([pick(ranked[g]) for g in groups[:n_points]])


#: Tool Flow's predicted closure above this is a closing jaw (the tool's "contact", paper Table II "Tool Flow").
TOOL_CLOSURE_THRESHOLD = 0.5


def tool_flow_grasp_point(tool_positions_m: np.ndarray, closure: np.ndarray, points_m: np.ndarray, *,
                          threshold: float = TOOL_CLOSURE_THRESHOLD) -> tuple[int, np.ndarray] | None:
    """Tool Flow's grasp point of one tool: the point of ``points_m`` nearest the tool's predicted position at the
    first step whose predicted closure exceeds ``threshold`` (the jaw is predicted to close there).

    Not one of :data:`GRASP_METHODS`: it reads a tool-flow prediction (the tool's own future positions), not the
    object queries' contact flow that :func:`select_grasp_points` ranks.

    Args:
        tool_positions_m: (H, 3) predicted jaw-midpoint positions p_{t+h}, h = 1..H, metres, object frame.
        closure: (H,) predicted closure of the tool in [0, 1].
        points_m: (M, 3) candidate object points (the cloud P_t, or the object queries), same frame; non-finite
            rows are never chosen.

    Returns:
        (j, point): the horizon index j (step t + j + 1) and the (3,) chosen point; None when the closure never
        exceeds ``threshold`` within the horizon or no candidate is finite.
    """
    pos = np.asarray(tool_positions_m, np.float64).reshape(-1, 3)
    c = np.nan_to_num(np.asarray(closure, np.float64).reshape(-1), nan=0.0)
    if c.shape[0] != pos.shape[0]:
        raise ValueError(f"tool_flow_grasp_point: {pos.shape[0]} positions but {c.shape[0]} closure values")
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    onset = np.flatnonzero(c > threshold)
    if onset.size == 0 or len(pts) == 0:
        return None
    j = int(onset[0])
    return j, pts[int(np.argmin(np.linalg.norm(pts - pos[j], axis=1)))].copy()


def tool_flow_decision_grasp_point(tool_positions_m: np.ndarray, closure: np.ndarray, points_m: np.ndarray, *,
                                   threshold: float = TOOL_CLOSURE_THRESHOLD) -> tuple[int, np.ndarray, bool] | None:
    """Tool Flow's grasp point of one tool at a decision state (Table II): defined whenever a candidate exists, so
    every method is scored on the same states.

    - The tool's closure is predicted to exceed ``threshold`` within the horizon: :func:`tool_flow_grasp_point`
      (the candidate nearest its predicted position at the first such step); ``closing`` is True.
    - It is not (the rule has no closing step): the tool's closest approach, the candidate nearest the predicted
      trajectory, at the first step whose predicted position is nearest any candidate (the paper's "the nearest
      object point once a tool comes within a distance threshold", with the threshold relaxed until the predicted
      tool comes within it); ``closing`` is False.

    Args: as :func:`tool_flow_grasp_point`; non-finite predicted positions are never the closest approach.

    Returns:
        (j, point, closing): the horizon index j (step t + j + 1), the (3,) chosen point and whether a closing was
        predicted; None only when no candidate (or no predicted position) is finite.
    """
    found = tool_flow_grasp_point(tool_positions_m, closure, points_m, threshold=threshold)
    if found is not None:
        return found[0], found[1], True
    pos = np.asarray(tool_positions_m, np.float64).reshape(-1, 3)
    pts = np.asarray(points_m, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    ok = np.isfinite(pos).all(axis=1)
    if len(pts) == 0 or not ok.any():
        return None
    d = np.linalg.norm(pos[:, None] - pts[None], axis=-1)  # (H, M)
    d[~ok] = np.inf
    j, i = np.unravel_index(int(np.argmin(d)), d.shape)  # row-major: the first step at the minimum
    return int(j), pts[int(i)].copy(), False


def holm(pvalues: list[float] | np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control), NaN entries left out and kept NaN."""
    p = np.asarray(pvalues, np.float64)
    out = np.full_like(p, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = len(ok)
    running = 0.0
    for rank, i in enumerate(ok[np.argsort(p[ok], kind="stable")]):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def paired_comparison(ours: np.ndarray, baseline: np.ndarray, *, seed: int = 0,
                      n_resamples: int = 2000) -> dict[str, float]:
    """SurgFlow against one baseline on the same decision states (paper, Table "Grasp point accuracy").

    The paired improvement d = baseline error - SurgFlow error is tested with a one-sided Wilcoxon
    signed-rank test (``scipy.stats.wilcoxon(d, alternative="greater")``: H1 SurgFlow is closer) and its
    median gets a ``scipy.stats.bootstrap`` 95 % percentile interval (seeded; percentile rather than BCa
    because medians of tied errors make BCa's acceleration degenerate).

    Returns:
        ``n``, ``delta_median_mm``, ``ci_low_mm``, ``ci_high_mm`` and ``p`` (unadjusted; see :func:`holm`);
        NaN figures for fewer than 2 pairs or when all differences are zero.
    """
    from scipy import stats

    d = np.asarray(baseline, np.float64) - np.asarray(ours, np.float64)
    d = d[np.isfinite(d)]
    out = {"n": float(len(d)), "delta_median_mm": float(np.median(d)) if len(d) else math.nan,
           "ci_low_mm": math.nan, "ci_high_mm": math.nan, "p": math.nan}
    if len(d) < 2 or not np.any(d != 0):
        return out
    out["p"] = float(stats.wilcoxon(d, alternative="greater").pvalue)
    ci = stats.bootstrap((d,), np.median, confidence_level=0.95, n_resamples=n_resamples, method="percentile",
                         random_state=np.random.default_rng(seed)).confidence_interval
    out["ci_low_mm"], out["ci_high_mm"] = float(ci.low), float(ci.high)
    return out


def median_iqr(x: np.ndarray) -> tuple[float, float, float]:
    """(median, 25th, 75th percentile) of the finite values; NaNs when there are none."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (math.nan, math.nan, math.nan)
    q25, q50, q75 = np.percentile(x, [25, 50, 75])
    return (float(q50), float(q25), float(q75))


def grasp_point_summary(errors_mm: dict[str, np.ndarray], tasks: np.ndarray, *, seed: int = 0) -> dict:
    """Median [IQR] per task and overall for each method, and SurgFlow's paired comparisons (Holm-adjusted
    over the baselines) per task and overall.

    Args:
        errors_mm: method -> (D,) grasp-point error at each of D decision states, mm (``surgflow`` required).
        tasks: (D,) task name of each decision state.

    Returns:
        ``{"n": {task: D_task}, "median_iqr_mm": {method: {task: [median, q25, q75]}},
        "comparisons": {task: {baseline: {... "p_holm"}}}}``, with the task ``all`` for every state.
    """
    tasks = np.asarray(tasks).astype(str)
    groups = {t: tasks == t for t in sorted(set(tasks.tolist()))}
    groups["all"] = np.ones(len(tasks), bool)
    out: dict = {"n": {t: int(m.sum()) for t, m in groups.items()},
                 "median_iqr_mm": {meth: {t: list(median_iqr(e[m])) for t, m in groups.items()}
                                   for meth, e in errors_mm.items()},
                 "comparisons": {}}
    ours = errors_mm["surgflow"]
    for t, m in groups.items():
        comp = {b: paired_comparison(ours[m], e[m], seed=seed) for b, e in errors_mm.items() if b != "surgflow"}
        for b, p in zip(comp, holm([c["p"] for c in comp.values()])):
            comp[b]["p_holm"] = float(p)
        out["comparisons"][t] = comp
    return out


def validation_metrics(
    sample_flows: np.ndarray,
    sample_contacts: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    queries_m: np.ndarray,
    queries_prev_m: np.ndarray,
    contact_valid: np.ndarray | None = None,
    *,
    contact_threshold: float = 0.5,
) -> dict[str, float]:
    """Everything validation reports from k samples per frame (what ``metrics.csv`` holds).

    :func:`contact_flow_metrics` of the mean of the samples (``ade_mm``, ``contact_f1``, ...),
    ``sample_ade_mm`` / ``sample_fde_mm`` of the first sample alone, :func:`baseline_metrics`, and
    :func:`split_flow_metrics` (minADE@k, mean-of-samples ADE, per query state, constant velocity).

    Args:
        sample_flows: (S, M, K, H, 3) metres.  sample_contacts: (S, M, K, H) in [0, 1].
        target, valid, queries_m, queries_prev_m: as in :func:`split_flow_metrics` (non-finite targets
        must already be marked invalid and zeroed).
        contact_valid: where contact is scored (:func:`contact_flow_metrics`); None: ``valid``.
    """
    flows = np.asarray(sample_flows)
    contacts = np.asarray(sample_contacts)
    kw = {"contact_threshold": contact_threshold, "contact_valid": contact_valid}
    out = contact_flow_metrics(flows.mean(0), contacts.mean(0), target, valid, queries_m, **kw)
    one = contact_flow_metrics(flows[0], contacts.mean(0), target, valid, queries_m, **kw)
    out.update(sample_ade_mm=one["ade_mm"], sample_fde_mm=one["fde_mm"])
    out.update(baseline_metrics(target, valid, queries_m, **kw))
    out.update(split_flow_metrics(flows, target, valid, queries_m, queries_prev_m))
    return out
