"""``splines``: cubic B-spline smoothing of the 3D query trajectories, and the flow targets (Eqs. 1-2).

``splines: bspline`` fits, per query and per axis, a cubic smoothing B-spline over frame index
(``scipy.interpolate.make_splrep``, ``k=3``) through the frames where ``lift3d.visibility`` holds. The
smoothing condition is ``sum (y_i - s(t_i))^2 <= s`` with ``s = n sigma^2``: ``sigma = noise_mm`` is the
expected per-axis noise of a lifted point and ``n`` the segment's sample count, so the spline may deviate
from the samples by about one noise standard deviation on average.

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

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput


def segments(valid: np.ndarray, max_gap_frames: int) -> list[np.ndarray]:
    """Split the indices of ``valid`` (T,) bool into runs whose internal gaps are <= ``max_gap_frames``."""
    idx = np.flatnonzero(np.asarray(valid, dtype=bool))
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) - 1 > max_gap_frames) + 1
    return np.split(idx, cuts)


def smooth_trajectory(
    points_m: np.ndarray, valid: np.ndarray, *, noise_m: float, max_gap_frames: int, min_samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """Cubic smoothing-spline fit of one query's trajectory.

    Args:
        points_m: (T, 3) positions, metres (any frame); rows where ``valid`` is False are ignored.
        valid: (T,) bool.
        noise_m: per-axis noise standard deviation sigma, metres; ``s = n sigma^2`` per segment.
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
        s = seg.size * noise_m**2
        span = np.arange(seg[0], seg[-1] + 1)
        for a in range(3):
            spl = make_splrep(x, p[seg, a], k=3, s=s)
            out[span, a] = spl(span.astype(np.float64))
        cov[span] = True
    return out, cov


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

    noise_mm: float = 1.0
    """Expected per-axis noise of a lifted query, millimetres; smoothing s = n * noise^2."""
    max_gap_frames: int = 10
    """Longest run of invalid frames a spline bridges; longer gaps split the trajectory."""
    min_samples: int = 6
    """Fewest valid frames of a kept segment (>= 4)."""

    def __post_init__(self) -> None:
        if not self.noise_mm >= 0:
            raise ConfigError(f"SplinesBsplineConfig.noise_mm must be >= 0 (mm), got {self.noise_mm!r}")
        if self.max_gap_frames < 0:
            raise ConfigError(f"SplinesBsplineConfig.max_gap_frames must be >= 0, got {self.max_gap_frames!r}")
        if self.min_samples < 4:
            raise ConfigError(
                f"SplinesBsplineConfig.min_samples must be >= 4 (a cubic spline needs 4 points), got {self.min_samples!r}"
            )


@register_stage
class SplinesBspline(EpisodeStage):
    """``splines: bspline``: per-query cubic smoothing splines of ``lift3d.queries_obj_m``."""

    name = "splines"
    impl = "bspline"
    version = "1"
    config_cls = SplinesBsplineConfig
    inputs = ("lift3d",)
    outputs = ("queries_smooth_m", "coverage")

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Smooth ``lift3d.queries_obj_m`` (T, K, 3) where ``lift3d.visibility`` (T, K) holds."""
        cfg = self.config
        q = np.asarray(inputs["lift3d"]["queries_obj_m"], dtype=np.float64)
        vis = np.asarray(inputs["lift3d"]["visibility"], dtype=bool)
        T, K = vis.shape
        out = np.full((T, K, 3), np.nan, dtype=np.float32)
        cov = np.zeros((T, K), dtype=bool)
        for k in range(K):
            s, c = smooth_trajectory(
                q[:, k], vis[:, k], noise_m=cfg.noise_mm * 1e-3, max_gap_frames=cfg.max_gap_frames,
                min_samples=cfg.min_samples,
            )
            out[:, k] = s
            cov[:, k] = c
        warnings = []
        if not cov.any():
            warnings.append(
                f"episode {ctx.episode}: no query trajectory has {cfg.min_samples} valid frames without a gap "
                f"longer than {cfg.max_gap_frames}; there is no flow to learn from (check tracks2d and lift3d)"
            )
        return {"queries_smooth_m": out, "coverage": cov}, StageOutput(
            meta={"coverage_fraction": float(cov.mean())}, warnings=warnings
        )
