"""``splines``: cubic B-spline smoothing of the 3D query trajectories, and the flow targets (Eqs. 1-2).

``splines: bspline`` fits, per query and per axis, a cubic smoothing B-spline over frame index
(``scipy.interpolate.make_splrep``, ``k=3``) through the frames where ``lift3d.visibility`` holds. The
smoothing condition is ``sum (y_i - s(t_i))^2 <= s`` with ``s = n sigma^2``: ``sigma = noise_mm`` is the
expected per-axis noise of a lifted point and ``n`` the segment's sample count, so the spline may deviate
from the samples by about one noise standard deviation on average. With ``estimate_noise: true``
(default) sigma is estimated per segment from the samples themselves, robustly:
``sigma = 1.4826 MAD(second differences) / sqrt(6)`` over runs of three consecutive valid frames (for white
noise of standard deviation sigma a second difference has standard deviation ``sqrt(6) sigma``; the median
ignores the few frames where the point accelerates), pooled over the three axes, and never below
``noise_mm``, which is then the floor. A smoothing spline uses its whole residual budget, so an
overestimated sigma is not harmless: it bends every trajectory by about sigma (with the former fixed 1 mm the
smoothing itself was the largest term of the track error on the simulator, whose lifted points jitter by
~0.01-0.3 mm).

Gaps: a run of more than ``max_gap_frames`` consecutive invalid frames splits the trajectory into
independent segments; a spline never bridges such a gap (the query may have been occluded while the
object moved in an unknown way). Shorter gaps are interpolated. Segments with fewer than
``min_samples`` valid frames are dropped. Coverage is the span ``[first, last]`` valid frame of each kept
segment; no extrapolation.

Outputs:

- ``queries_smooth_m``: (T, K, 3) float32, metres, object frame; NaN where not covered.
- ``coverage``: (T, K) bool.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import make_splrep

from flowkit.errors import ConfigError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput
from flowkit.geometry.rigid import rigid_fit


def segments(valid: np.ndarray, max_gap_frames: int) -> list[np.ndarray]:
    """Split the indices of ``valid`` (T,) bool into runs whose internal gaps are <= ``max_gap_frames``."""
    idx = np.flatnonzero(np.asarray(valid, dtype=bool))
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) - 1 > max_gap_frames) + 1
    return np.split(idx, cuts)


def estimate_noise_m(points_m: np.ndarray, valid: np.ndarray) -> float:
    """Robust per-axis noise standard deviation of one trajectory, metres; NaN with < 3 usable triples.

    ``1.4826 * median(|p[t+1] - 2 p[t] + p[t-1]|) / sqrt(6)`` over frames where ``t-1, t, t+1`` are all
    valid, pooled over the three axes. ``points_m``: (T, 3); ``valid``: (T,) bool.
    """
    p = np.asarray(points_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(p), axis=1)
    tri = ok[:-2] & ok[1:-1] & ok[2:]
    if int(tri.sum()) < 3:
        return float("nan")
    d2 = (p[2:] - 2.0 * p[1:-1] + p[:-2])[tri]
    return float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0))


def smooth_trajectory(
    points_m: np.ndarray, valid: np.ndarray, *, noise_m: float, max_gap_frames: int, min_samples: int,
    estimate_noise: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Cubic smoothing-spline fit of one query's trajectory.

    Args:
        points_m: (T, 3) positions, metres (any frame); rows where ``valid`` is False are ignored.
        valid: (T,) bool.
        noise_m: per-axis noise standard deviation sigma, metres; ``s = n sigma^2`` per segment. With
            ``estimate_noise`` it is the floor of the per-segment estimate (:func:`estimate_noise_m`).
        max_gap_frames: longest run of invalid frames a spline bridges.
        min_samples: fewest valid samples of a kept segment (>= 4, a cubic needs k + 1 points).

    Returns:
        ``(smooth_m, coverage)``: (T, 3) float64, NaN outside coverage; (T,) bool.
    """
    p = np.asarray(points_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(p), axis=1)
    T = p.shape[0]
    out = np.full((T, 3), np.nan)
    cov = np.zeros(T, dtype=bool)
    for seg in segments(ok, max_gap_frames):
        if seg.size < min_samples:
            continue
        x = seg.astype(np.float64)
        sigma = noise_m
        if estimate_noise:
            seg_valid = np.zeros(T, dtype=bool)
            seg_valid[seg] = True
            est = estimate_noise_m(p, seg_valid)
            sigma = max(noise_m, est) if np.isfinite(est) else noise_m
        s = seg.size * sigma**2
        span = np.arange(seg[0], seg[-1] + 1)
        for a in range(3):
            spl = make_splrep(x, p[seg, a], k=3, s=s)
            out[span, a] = spl(span.astype(np.float64))
        cov[span] = True
    return out, cov


def predict_occluded(
    points_m: np.ndarray, valid: np.ndarray, *, min_support: int, rigid_tol_m: float, neighbors: int
) -> tuple[np.ndarray, np.ndarray]:
    """Positions of queries that are not valid, from the rigid motion of the valid ones.

    For a query lost at frame ``t`` whose nearest valid frame is ``s`` (the last one before ``t``, else the
    first one after), the queries valid at both ``s`` and ``t`` (at least ``min_support``) give a rigid
    motion ``s -> t`` (:func:`flowkit.geometry.rigid.rigid_fit`); the lost query's position at ``s`` mapped by
    it is the prediction. The object-wide motion is used when it fits all supports within ``rigid_tol_m``
    (RMS; a rigid needle, or a still scene); otherwise the motion of the query's ``neighbors`` nearest
    supports (at ``s``), when that local one fits within ``rigid_tol_m`` (a locally rigid patch of tissue).
    No prediction otherwise. Predictions are made from valid samples only, never from other predictions.

    Args:
        points_m: (T, K, 3) positions, metres, object frame; read only where ``valid``.
        valid: (T, K) bool.

    Returns:
        ``(filled, predicted)``: (T, K, 3) float64, the valid samples plus the predictions (NaN elsewhere),
        and (T, K) bool, True where a position was predicted.
    """
    q = np.asarray(points_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(q), axis=2)
    T, K = ok.shape
    filled = np.where(ok[..., None], q, np.nan)
    predicted = np.zeros((T, K), dtype=bool)
    # nearest valid frame of each (t, k): the last one before t, else the first one after
    ref = np.full((T, K), -1)
    last = np.full(K, -1)
    for t in range(T):
        last = np.where(ok[t], t, last)
        ref[t] = last
    nxt = np.full(K, -1)
    for t in range(T - 1, -1, -1):
        nxt = np.where(ok[t], t, nxt)
        ref[t] = np.where(ref[t] < 0, nxt, ref[t])
    for t in range(T):
        lost = np.flatnonzero(~ok[t] & (ref[t] >= 0))
        for s in np.unique(ref[t, lost]):
            ks = lost[ref[t, lost] == s]
            sup = np.flatnonzero(ok[s] & ok[t])
            if sup.size < max(min_support, 3):
                continue
            R, tr, rms = rigid_fit(q[s, sup], q[t, sup])
            if rms <= rigid_tol_m:
                filled[t, ks] = q[s, ks] @ R.T + tr
                predicted[t, ks] = True
                continue
            for k in ks:
                near = sup[np.argsort(np.linalg.norm(q[s, sup] - q[s, k], axis=1), kind="stable")[:neighbors]]
                if near.size < max(min_support, 3):
                    continue
                R, tr, rms = rigid_fit(q[s, near], q[t, near])
                if rms <= rigid_tol_m:
                    filled[t, k] = R @ q[s, k] + tr
                    predicted[t, k] = True
    return filled, predicted


def flow_targets(
    queries_smooth_m: np.ndarray, contact: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Contact-flow training targets, Eqs. (1)-(2): ``y_{t,h} = (q_{t+h} - q_t, c_{t+h})``, h = 1..H.

    Args:
        queries_smooth_m: (T, K, 3) smoothed query positions, metres, object frame; NaN where not covered.
        contact: (T, K) filtered contact ``c_t^i`` in [0, 1] (Eq. 4).
        horizon: H >= 1.

    Returns:
        ``(targets, valid)``: (T, K, H, 4) float32 with ``targets[t, i, h-1] = (dx, dy, dz, c_{t+h})``
        (metres, object frame) and (T, K, H) bool. Invalid entries (``t + h >= T``, or either end not
        covered, or a NaN contact) are NaN in ``targets`` and False in ``valid``.
    """
    q = np.asarray(queries_smooth_m, dtype=np.float64)
    c = np.asarray(contact, dtype=np.float64)
    if q.ndim != 3 or q.shape[2] != 3:
        raise ValueError(f"queries_smooth_m must be (T, K, 3), got {q.shape}")
    if c.shape != q.shape[:2]:
        raise ValueError(f"contact must be (T, K) = {q.shape[:2]}, got {c.shape}")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    T, K = c.shape
    H = int(horizon)
    targets = np.full((T, K, H, 4), np.nan, dtype=np.float32)
    valid = np.zeros((T, K, H), dtype=bool)
    covered = np.all(np.isfinite(q), axis=2)
    for h in range(1, H + 1):
        if h >= T:
            break
        ok = covered[:-h] & covered[h:] & np.isfinite(c[h:])
        disp = q[h:] - q[:-h]
        targets[: T - h, :, h - 1, :3] = np.where(ok[..., None], disp, np.nan)
        targets[: T - h, :, h - 1, 3] = np.where(ok, c[h:], np.nan)
        valid[: T - h, :, h - 1] = ok
    return targets, valid


@dataclass(frozen=True, kw_only=True)
class SplinesBsplineConfig(StageConfig):
    """Cubic smoothing B-splines over frame index."""

    noise_mm: float = 0.1
    """Per-axis noise sigma of a lifted query, millimetres, smoothing s = n * sigma^2; with
    ``estimate_noise`` the floor of the per-segment estimate."""
    estimate_noise: bool = True
    """Estimate sigma per segment from the samples' second differences (never below ``noise_mm``)."""
    max_gap_frames: int = 10
    """Longest run of invalid frames a spline bridges; longer gaps split the trajectory."""
    min_samples: int = 6
    """Fewest valid frames of a kept segment (>= 4)."""
    predict_occluded: bool = False
    """Fill the frames where a query is not visible with the rigid motion of the visible ones (object-wide,
    else its nearest neighbours') before fitting, when that motion is rigid within ``rigid_tol_mm``
    (:func:`predict_occluded`). Off by default: on the simulator it covered more queries but worsened the
    track error and contact recall (docs/extraction.md)."""
    rigid_tol_mm: float = 0.5
    """Largest RMS residual of a rigid motion used for prediction, millimetres."""
    min_support: int = 6
    """Fewest visible queries (at both frames) behind a predicted position."""
    neighbors: int = 8
    """Neighbours of the local rigid motion when the object-wide one does not fit."""
    carry_radius_mm: float = 0.0
    """> 0: before fitting, a query that is not visible follows the closed jaw that holds it: one whose last seen
    position lay within this radius of a closed jaw's midpoint (``tools``, which must then come before
    ``splines``) moves with that jaw while it stays closed (:class:`flowkit.geometry.carry.JawCarry`: translation
    only, vetoed while the visible queries stay put beside a moving jaw). Those frames are ``carried``. 0 (default):
    off. The online driver carries the same way (docs/extraction.md, "splines")."""

    def __post_init__(self) -> None:
        if not self.noise_mm >= 0:
            raise ConfigError(f"SplinesBsplineConfig.noise_mm must be >= 0 (mm), got {self.noise_mm!r}")
        if not self.carry_radius_mm >= 0:
            raise ConfigError(f"SplinesBsplineConfig.carry_radius_mm must be >= 0 (mm; 0: off), got {self.carry_radius_mm!r}")
        if self.max_gap_frames < 0:
            raise ConfigError(f"SplinesBsplineConfig.max_gap_frames must be >= 0, got {self.max_gap_frames!r}")
        if not self.rigid_tol_mm > 0:
            raise ConfigError(f"SplinesBsplineConfig.rigid_tol_mm must be > 0 (mm), got {self.rigid_tol_mm!r}")
        if self.min_support < 3 or self.neighbors < self.min_support:
            raise ConfigError(
                f"SplinesBsplineConfig needs 3 <= min_support <= neighbors, got min_support={self.min_support!r}, "
                f"neighbors={self.neighbors!r}"
            )
        if self.min_samples < 4:
            raise ConfigError(
                f"SplinesBsplineConfig.min_samples must be >= 4 (a cubic spline needs 4 points), got {self.min_samples!r}"
            )


@register_stage
class SplinesBspline(EpisodeStage):
    """``splines: bspline``: per-query cubic smoothing splines of ``lift3d.queries_obj_m``."""

    name = "splines"
    impl = "bspline"
    version = "4"  # 4: the jaw carry (carry_radius_mm) and its ``carried`` output
    config_cls = SplinesBsplineConfig
    inputs = ("lift3d",)
    optional_inputs = ("tools",)
    outputs = ("queries_smooth_m", "coverage", "carried")

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Smooth ``lift3d.queries_obj_m`` (T, K, 3) where ``lift3d.visibility`` (T, K) holds."""
        cfg = self.config
        q = np.asarray(inputs["lift3d"]["queries_obj_m"], dtype=np.float64)
        vis = np.asarray(inputs["lift3d"]["visibility"], dtype=bool)
        T, K = vis.shape
        carried = np.zeros((T, K), dtype=bool)
        if cfg.carry_radius_mm > 0:
            if "tools" not in inputs:
                raise StageError(
                    f"splines.carry_radius_mm = {cfg.carry_radius_mm} needs the tools stage before splines in the "
                    "pipeline (move 'tools' above 'splines'), or set carry_radius_mm: 0",
                    episode=ctx.episode, stage=self.name)
            from flowkit.geometry.carry import carry_with_jaws

            pos, carried = carry_with_jaws(
                q, vis, np.asarray(inputs["tools"]["jaw_midpoint_obj_m"], dtype=np.float64),
                np.asarray(inputs["tools"]["jaw_closed"], dtype=bool), radius_m=cfg.carry_radius_mm * 1e-3)
            q = np.where(carried[..., None], pos, q)
        pred = np.zeros((T, K), dtype=bool)
        if cfg.predict_occluded:
            q, pred = predict_occluded(
                q, vis | carried, min_support=cfg.min_support, rigid_tol_m=cfg.rigid_tol_mm * 1e-3,
                neighbors=cfg.neighbors
            )
        use = vis | carried | pred
        out = np.full((T, K, 3), np.nan, dtype=np.float32)
        cov = np.zeros((T, K), dtype=bool)
        for k in range(K):
            s, c = smooth_trajectory(
                q[:, k], use[:, k], noise_m=cfg.noise_mm * 1e-3, max_gap_frames=cfg.max_gap_frames,
                min_samples=cfg.min_samples, estimate_noise=cfg.estimate_noise,
            )
            out[:, k] = s
            cov[:, k] = c
        warnings = []
        if not cov.any():
            warnings.append(
                f"episode {ctx.episode}: no query trajectory has {cfg.min_samples} valid frames without a gap "
                f"longer than {cfg.max_gap_frames}; there is no flow to learn from (check tracks2d and lift3d)"
            )
        return {"queries_smooth_m": out, "coverage": cov, "carried": carried}, StageOutput(
            meta={"coverage_fraction": float(cov.mean()), "predicted_fraction": float(pred.mean()),
                  "carried_fraction": float(carried.mean())}, warnings=warnings
        )
