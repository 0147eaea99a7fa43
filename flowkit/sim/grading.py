"""Two grades of extracted contact against a simulator recording's truth (``gt/``); docs/extraction.md,
"Grading contact".

A contact score is right or wrong only against a definition, and the simulator offers two, which answer
different questions:

- **Perception grade** (:func:`true_input_contact`): the same Eqs. (3)-(4), with the same parameters, run on
  the simulator's *true inputs* (true jaw closure ``g_t``, true jaw midpoint ``p^jaw_t`` by the ``tools``
  stage's rule, each query's true trajectory and true visibility) is the reference for the extracted contact
  (the equations run on the *extracted* inputs). Any difference is perception's: the equations and their
  parameters are the same on both sides. Scored as a continuous error (mean |c - c_true|) and as precision,
  recall and F1 of ``c > 0.5`` (:func:`grade_contact`).
- **Engagement grade** (:func:`engaged_queries`): against physical holding. A query is engaged at t when a
  jaw of the recording holds the object at t (the simulator's grasp constraint is on) and, for a rigid
  object, the query's true position lies within ``bar_radius_m`` (3 mm) of that jaw's bar (the segment
  from the pivot to the tips' midpoint), or, for a soft object, most of the query's support (its
  interpolation weights) lies on nodes the simulator marks for that jaw (``gt/contact.npy``: the anchored
  nodes and the nodes within 6 mm of the grasp centre). This is what the paper's contact means
  physically, independent of Eqs. (3)-(4)'s ``d_prox``, ``lambda`` and filter lag; a method that reaches
  it is right whatever its equations.

A query's true trajectory (:func:`attach_queries`): at its first covered frame ``t0`` the extracted query
is attached to its ``k`` nearest true surface points (``gt/tracks_world_m.npy``) with inverse-distance
weights; its true position at every t is the same weighted combination. For a rigid object this is the
body-pose rule exactly (an affine combination of rigidly moving points moves rigidly with them); for a soft
object it stands in for barycentric coordinates in the query's own cell (the recordings store nodes, not
cells). Its true visibility is the weighted vote of its support points' ``gt/track_visible.npy``.

The module is pure numpy over arrays (the caller loads stage caches and ``gt/``): the benchmarks
(``benchmarks/bench_extraction.py``, ``benchmarks/analyze_contact.py``) and the tests share it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from flowkit.etl.stages.contact import ContactFilteredConfig
from flowkit.sim.truth_dataset import filtered_contact, jaw_midpoint_world

#: Engagement of a rigid object: a held query within this of the holding jaw's bar (the issue's 2-3 mm).
BAR_RADIUS_M = 0.003
#: Engagement of a soft object: a held query whose support weights on the jaw's marked nodes reach this.
SUPPORT_SHARE = 0.5


@dataclass(frozen=True)
class TrueQueries:
    """Each extracted query's true trajectory (:func:`attach_queries`); world frame, metres."""

    position_world_m: np.ndarray
    """(T, K, 3) true position; NaN for a query never covered."""
    visible: np.ndarray
    """(T, K) bool true visibility (weighted vote of the support points); False for a query never covered."""
    support: np.ndarray
    """(K, k) indices of the support points in the recording's tracks (0 for a query never covered)."""
    weights: np.ndarray
    """(K, k) inverse-distance weights, each row summing to 1 (0 for a query never covered)."""
    attached: np.ndarray
    """(K,) bool: the query was covered at some frame (and so has a true trajectory)."""
    offset_m: np.ndarray
    """(K,) distance from the extracted query at ``t0`` to its nearest true surface point (NaN if unattached)."""


def attach_queries(queries_world_m: np.ndarray, coverage: np.ndarray, tracks_world_m: np.ndarray,
                   track_visible: np.ndarray, *, k: int = 4) -> TrueQueries:
    """The true trajectory and visibility of every extracted query (see the module docstring).

    Args:
        queries_world_m: (T, K, 3) extracted query positions, world frame, metres (NaN where unknown).
        coverage: (T, K) bool, where the extracted position is defined; each query is attached at its first
            covered frame.
        tracks_world_m: (T, M, 3) the recording's true surface points, world frame.
        track_visible: (T, M) bool their true visibility in the left image.
        k: support points per query (inverse-distance weights, floored at 0.1 mm).
    """
    q = np.asarray(queries_world_m, np.float64)
    cov = np.asarray(coverage, bool)
    tracks = np.asarray(tracks_world_m, np.float64)
    vis = np.asarray(track_visible, bool)
    T, K = cov.shape
    if q.shape != (T, K, 3) or tracks.shape[0] != T or vis.shape != tracks.shape[:2]:
        raise ValueError(f"attach_queries: queries {q.shape}, coverage {cov.shape}, tracks {tracks.shape} and "
                         f"track_visible {vis.shape} disagree on T, K or M")
    k = min(int(k), tracks.shape[1])
    pos = np.full((T, K, 3), np.nan)
    qvis = np.zeros((T, K), bool)
    support = np.zeros((K, k), np.int64)
    weights = np.zeros((K, k))
    offset = np.full(K, np.nan)
    attached = cov.any(axis=0)
    first = np.argmax(cov, axis=0)
    trees: dict[int, cKDTree] = {}
    for i in np.flatnonzero(attached):
        t0 = int(first[i])
        if not np.all(np.isfinite(q[t0, i])):
            attached[i] = False
            continue
        if t0 not in trees:
            trees[t0] = cKDTree(tracks[t0])
        tree = trees[t0]
        d, idx = tree.query(q[t0, i], k=k)
        d, idx = np.atleast_1d(d), np.atleast_1d(idx)
        w = 1.0 / np.maximum(d, 1e-4)
        w /= w.sum()
        support[i], weights[i], offset[i] = idx, w, d[0]
        pos[:, i] = np.einsum("j,tjc->tc", w, tracks[:, idx])
        qvis[:, i] = (vis[:, idx] * w[None, :]).sum(axis=1) > 0.5
    return TrueQueries(position_world_m=pos, visible=qvis, support=support, weights=weights,
                       attached=attached, offset_m=offset)


def true_input_contact(true_queries: TrueQueries, jaw_points_world_m: np.ndarray, jaw_closed: np.ndarray,
                       cfg: ContactFilteredConfig | None = None, *, midpoint: str = "grasp_center") -> np.ndarray:
    """The perception grade's reference: Eqs. (3)-(4) on the true inputs, (T, K) in [0, 1].

    Args:
        true_queries: :func:`attach_queries` of the extracted queries.
        jaw_points_world_m: (T, n, 3, 3) true jaw keypoints (tip a, tip b, pivot) of the n tools the extraction
            follows, in its order (``gt/jaw_points_world_m.npy`` indexed by the prompts' tools).
        jaw_closed: (T, n) bool true closure ``g_t`` of the same tools.
        cfg: the contact stage's parameters (the extraction's, so that only the inputs differ).
        midpoint: the ``tools`` stage's ``p^jaw`` rule (``grasp_center`` or ``tips``).

    Unattached queries get 0 (they are never scored: not covered).
    """
    cfg = cfg or ContactFilteredConfig()
    mid = jaw_midpoint_world(np.asarray(jaw_points_world_m, np.float64), midpoint)  # (T, n, 3)
    pos = np.nan_to_num(true_queries.position_world_m, nan=np.inf)  # evidence 0 for unattached queries
    return filtered_contact(pos, true_queries.visible, mid, np.asarray(jaw_closed, bool), cfg)


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|p - segment(a, b)| for p (..., 3) and a, b (3,)."""
    ab = b - a
    L2 = float(ab @ ab)
    s = np.zeros(p.shape[:-1]) if L2 == 0 else np.clip(((p - a) @ ab) / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


def engaged_queries(true_queries: TrueQueries, gt_contact: np.ndarray, jaw_points_world_m: np.ndarray, *,
                    rigid: bool, bar_radius_m: float = BAR_RADIUS_M, support_share: float = SUPPORT_SHARE) -> np.ndarray:
    """The engagement grade's label: (T, K) bool, a query physically held by some jaw at t (module docstring).

    Args:
        true_queries: :func:`attach_queries` of the extracted queries.
        gt_contact: (T, M, A) bool ``gt/contact.npy``: per arm, the surface points the simulator marks while
            that arm's jaw holds the object (all False while it holds nothing).
        jaw_points_world_m: (T, A, 3, 3) ``gt/jaw_points_world_m.npy`` (tip a, tip b, pivot) of the same arms.
        rigid: a rigid object (the bar rule) or a soft one (the support rule).
    """
    gtc = np.asarray(gt_contact, bool)
    jp = np.asarray(jaw_points_world_m, np.float64)
    T, _, A = gtc.shape
    K = true_queries.attached.shape[0]
    out = np.zeros((T, K), bool)
    holding = gtc.any(axis=1)  # (T, A)
    att = true_queries.attached
    for a in range(A):
        for t in np.flatnonzero(holding[:, a]):
            if rigid:
                tips = 0.5 * (jp[t, a, 0] + jp[t, a, 1])
                d = _distance_to_segment(true_queries.position_world_m[t], jp[t, a, 2], tips)
                out[t] |= att & (np.nan_to_num(d, nan=np.inf) <= bar_radius_m)
            else:
                share = (gtc[t, true_queries.support, a] * true_queries.weights).sum(axis=1)
                out[t] |= att & (share >= support_share)
    return out


@dataclass(frozen=True)
class ContactGrade:
    """Counts of one grade over the scored (t, query) samples; pooled by adding (:meth:`__add__`)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    samples: int = 0
    abs_error_sum: float = 0.0
    """Sum of |c - reference| (perception grade only; the engagement label is binary, the sum is of |c - 1{engaged}|)."""

    def __add__(self, other: ContactGrade) -> ContactGrade:
        return ContactGrade(tp=self.tp + other.tp, fp=self.fp + other.fp, fn=self.fn + other.fn,
                            samples=self.samples + other.samples, abs_error_sum=self.abs_error_sum + other.abs_error_sum)

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")

    @property
    def f1(self) -> float:
        """F1 of ``c > threshold``; NaN when there is neither a positive label nor a positive prediction."""
        return 2 * self.tp / (2 * self.tp + self.fp + self.fn) if self.tp + self.fp + self.fn else float("nan")

    @property
    def mean_abs_error(self) -> float:
        return self.abs_error_sum / self.samples if self.samples else float("nan")


def grade_contact(contact: np.ndarray, reference: np.ndarray, scored: np.ndarray, *,
                  threshold: float = 0.5) -> ContactGrade:
    """Score ``contact`` (T, K) against ``reference`` (T, K): a contact in [0, 1] (thresholded like ``contact``)
    or a bool label, over the ``scored`` (T, K) samples (the covered ones)."""
    c = np.asarray(contact, np.float64)
    r = np.asarray(reference)
    m = np.asarray(scored, bool) & np.isfinite(c)
    pred = c > threshold
    lab = r if r.dtype == bool else np.asarray(r, np.float64) > threshold
    ref_val = np.asarray(r, np.float64)
    return ContactGrade(tp=int((pred & lab & m).sum()), fp=int((pred & ~lab & m).sum()),
                        fn=int((~pred & lab & m).sum()), samples=int(m.sum()),
                        abs_error_sum=float(np.abs(c - ref_val)[m].sum()))


#: Frames after a true grasp onset in which the grasped query's contact must rise (the extraction's filter lag).
GRASP_WINDOW = 15
#: Rises within this of the largest count as the same (the plateau of Eq. (3) around the jaw).
PLATEAU_TOLERANCE = 0.01


def _positions_near(q: np.ndarray, coverage: np.ndarray, t: int) -> np.ndarray:
    """(K, 3) each query's position at frame ``t``, or at its covered frame nearest ``t``; inf if never covered."""
    out = np.full((q.shape[1], 3), np.inf)
    for j in np.flatnonzero(coverage.any(axis=0)):
        covered = np.flatnonzero(coverage[:, j])
        out[j] = q[covered[np.argmin(np.abs(covered - t))], j]
    return out


def grasp_point_errors_m(queries_world_m: np.ndarray, coverage: np.ndarray, contact: np.ndarray,
                         gt_contact: np.ndarray, grasp_points_world_m: dict, tracks_world_m: np.ndarray, *,
                         arc: bool, window: int = GRASP_WINDOW) -> list[float]:
    """Grasp-point error per arm with a true grasp point, metres; ``inf`` when no query's contact rises.

    At the arm's first true contact onset ``t_on`` (``gt_contact[:, :, a]`` first true), the query whose
    contact rises most within ``[t_on, t_on + window)`` (over its value at ``t_on - 1``, so that a region
    already held by the other arm is not picked again; of a plateau of equal rises, the query nearest the
    plateau's middle) is the extracted grasp point, at its position at ``t_on`` (or its nearest covered
    frame). The error is along the needle's arc when ``arc`` (the circle
    fitted to the true points at ``t_on``, :func:`flowkit.train.metrics.fit_circle`), Euclidean otherwise.
    Arms whose onsets fall within one ``window`` (a bimanual grasp) split the queries between them by their
    true grasp points: the extracted contact is a maximum over tools and cannot say which arm a rise is for.

    Args:
        grasp_points_world_m: ``gt/outcome.json: grasp_point_world_m`` (arm -> (3,) or None), in arm order of
            ``gt_contact``'s last axis.
    """
    from flowkit.train.metrics import arc_distance_m, fit_circle

    errs: list[float] = []
    q = np.asarray(queries_world_m, np.float64)
    arms = list(grasp_points_world_m)
    onsets: dict[str, int] = {}
    for a, arm in enumerate(arms):
        hit = np.flatnonzero(gt_contact[:, :, a].any(axis=1)) if a < gt_contact.shape[2] else np.zeros(0, int)
        if grasp_points_world_m[arm] is not None and hit.size:
            onsets[arm] = int(hit[0])
    for arm, t_on in onsets.items():
        gp = grasp_points_world_m[arm]
        win = np.asarray(contact[t_on:t_on + window], np.float64)
        before = contact[t_on - 1] if t_on > 0 else np.zeros(contact.shape[1])
        peak = np.where(coverage[t_on:t_on + window] & np.isfinite(win), win, -np.inf).max(axis=0)
        rise = peak - np.nan_to_num(before, nan=0.0)
        # Arms that grasp within the same window (bimanual_reveal's two arms close together) rise together in
        # the per-query maximum over tools: each takes the queries nearer its own true grasp point than the
        # others' (at t_on, or a query's nearest covered frame). Sequential grasps are told apart by the rise.
        at_on = _positions_near(q, coverage, t_on)
        rivals = [np.asarray(grasp_points_world_m[o], np.float64) for o, t in onsets.items()
                  if o != arm and abs(t - t_on) < window]
        if rivals:
            own = np.linalg.norm(at_on - np.asarray(gp, np.float64), axis=1)
            nearest_rival = np.min([np.linalg.norm(at_on - r, axis=1) for r in rivals], axis=0)
            rise = np.where(own <= nearest_rival, rise, -np.inf)
        if not np.isfinite(rise).any() or rise.max() <= 0:
            errs.append(float("inf"))
            continue
        # Eq. (3)'s plateau (every query within d_prox of the jaw) rises alike: of the queries within
        # PLATEAU_TOLERANCE of the largest rise, the one nearest their mean position (the plateau's middle).
        top = np.flatnonzero(rise >= rise.max() - PLATEAU_TOLERANCE)
        i = int(top[np.argmin(np.linalg.norm(at_on[top] - at_on[top].mean(axis=0), axis=1))])
        p, g = at_on[i], np.asarray(gp, np.float64)
        if arc:
            errs.append(arc_distance_m(p, g, *fit_circle(np.asarray(tracks_world_m[t_on], np.float64))))
        else:
            errs.append(float(np.linalg.norm(p - g)))
    return errs


__all__ = [
    "BAR_RADIUS_M",
    "GRASP_WINDOW",
    "SUPPORT_SHARE",
    "ContactGrade",
    "TrueQueries",
    "attach_queries",
    "engaged_queries",
    "grade_contact",
    "grasp_point_errors_m",
    "true_input_contact",
]
