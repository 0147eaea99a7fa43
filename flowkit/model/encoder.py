"""Observation encoder g_phi (Eq. 5): z_t = g_phi(P_{t-1}, P_t, Q_t).

A shared PointNet++ backbone encodes each cloud into per-point features z^pc (N x C); per-query features
z^q_t (K x C) are the inverse-distance interpolation of z^pc_t at the query locations from their k nearest
neighbours in P_t. The conditioning tokens are [z^pc_{t-1}, z^pc_t, z^q_t] concatenated along the token
axis. With ``ModelConfig.cloud_tokens > 0`` each cloud contributes only that many FPS-selected per-point
features (its full-resolution features still feed the query interpolation), which bounds the
cross-attention cost at inference. Per-point features are then propagated only to the points that use
them (the token points and the queries' nearest neighbours), giving exactly the rows of the full
propagation at a fraction of its cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from flowkit.model.config import ModelConfig
from flowkit.model.pointnet2 import (
    PointNet2Backbone,
    farthest_point_sample,
    gather_points,
    interpolate,
    knn_weights,
)


@dataclass
class Conditioning:
    """z_t, computed once per observation and reused by every Euler step (Eq. 9).

    Attributes:
        query_features: (B, K, C) z^q_t, added to each query token of the velocity field.
        tokens: (B, T, C) the conditioning token set, T = 2 * cloud tokens + K.
        query_key_mask: (B, K) bool or None: False for queries no attention may read (never seen);
            None: every query is a key.
        token_key_mask: (B, T) bool or None: the same for the conditioning tokens (cloud tokens always on).
    """

    query_features: Tensor
    tokens: Tensor
    query_key_mask: Tensor | None = None
    token_key_mask: Tensor | None = None


def real_mask(count: Tensor, n: int) -> Tensor:
    """(B,) real-point counts -> (B, N) bool, True for rows ``< count`` (the rest repeat real rows)."""
    return torch.arange(n, device=count.device)[None, :] < count.reshape(-1, 1)


def _masked_centroid(cloud: Tensor, real: Tensor) -> Tensor:
    w = real.to(cloud.dtype)[..., None]
    return (cloud * w).sum(1) / w.sum(1).clamp_min(1.0)


def cloud_motion(
    cloud_prev: Tensor,
    cloud_now: Tensor,
    *,
    at_prev: bool = True,
    real_prev: Tensor | None = None,
    real_now: Tensor | None = None,
    align: bool = False,
) -> Tensor:
    """Nearest-neighbour motion P_{t-1} -> P_t at each point of one cloud, metres, object frame.

    Args:
        cloud_prev, cloud_now: (B, N, 3) P_{t-1} and P_t (padding rows repeat real points, so they get
            the motion of the point they repeat).
        at_prev: True: for each p in P_{t-1}, NN_{P_t}(p + s) - p; False: for each p in P_t,
            p - NN_{P_{t-1}}(p - s).
        real_prev, real_now: (B, N) bool, the real rows of each cloud (:func:`real_mask`); only they are
            neighbours and enter the centroids. None: every row.
        align: True: s is estimated from two starts, 0 and the shift between the centroids of the real
            points (so a translation larger than the point spacing is matched to the right points), each
            refined twice to the median offset of its matches, keeping per sample the one whose matches
            fit best (robust to points entering or leaving the cloud), on at most SHIFT_SEARCH_ROWS
            evenly spaced rows of a dense cloud; False: s = 0 (plain nearest neighbour).

    Returns:
        (B, N, 3) forward displacements: exactly 0 for a static cloud (same real points, any order) and
        exactly the shift for a translated one when ``align`` (up to float rounding).
    """
    src, src_real, dst, dst_real = (
        (cloud_prev, real_prev, cloud_now, real_now) if at_prev else (cloud_now, real_now, cloud_prev, real_prev)
    )
    # Only real rows are neighbours and enter the medians, and they all lie before the batch's last real row:
    # the search runs on those leading rows alone (a needle fills ~100 of 1024), on at most SHIFT_SEARCH_ROWS
    # of them per sample, and the output on every row.
    dst, dst_real = _leading_real(dst, dst_real)
    src_all = src
    src, src_real = _leading_real(src, src_real)
    src_centroid = _masked_centroid(src, torch.ones_like(src[..., 0], dtype=torch.bool) if src_real is None else src_real)
    src, src_real = _search_rows(src, src_real)

    on_cpu = dst.device.type == "cpu" and not dst.requires_grad
    nearest_np = _kdtree_nearest_np(dst, dst_real) if on_cpu else None
    nearest = None if nearest_np is None else _kdtree_nearest(nearest_np)

    def match(shift: Tensor, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Matched offsets NN(p + shift) - p (B, n, 3) over ``rows`` (default: the searched rows) and the median
        match distance over the real ones (B, 1, 1)."""
        pts = src if rows is None else rows
        if nearest is not None:
            d_min, nn_idx = nearest(pts + shift)
        else:
            dist = torch.cdist(pts + shift, dst)
            if dst_real is not None:
                dist = dist.masked_fill(~dst_real[:, None, :], float("inf"))
            d_min, nn_idx = dist.min(dim=-1, keepdim=True)  # (B, n, 1)
        if rows is not None:
            return gather_points(dst, nn_idx)[:, :, 0] - pts, d_min
        if src_real is not None:
            d_min = d_min.masked_fill(~src_real[..., None], float("nan"))
        return gather_points(dst, nn_idx)[:, :, 0] - pts, d_min.nanmedian(dim=1, keepdim=True).values

    if not align:
        offset, _ = match(torch.zeros_like(src[:, :1]), src_all)
        return offset if at_prev else -offset
    centroid = _masked_centroid(dst, torch.ones_like(dst[..., 0], dtype=torch.bool) if dst_real is None else dst_real)
    centroid = centroid - src_centroid
    if (nearest_np is not None and _ALIGNED_IN_NUMPY and not src_all.requires_grad
            and src.dtype in (torch.float32, torch.float64)):
        best_off = _aligned_offsets_cpu(src, src_real, src_all, dst, centroid, nearest_np)
        return best_off if at_prev else -best_off
    # Two starts, no shift and the centroid shift (right for a translation beyond the point spacing, but
    # moved when points enter or leave the cloud, and a needle's points slide along it); each refined
    # twice to the median matched offset; per sample the start whose matches fit best (median distance).
    best_shift, best_fit = None, None
    for shift in (torch.zeros_like(src[:, :1]), centroid[:, None, :]):
        for _ in range(2):
            off, _ = match(shift)
            if src_real is not None:
                off = off.masked_fill(~src_real[..., None], float("nan"))
            shift = off.nanmedian(dim=1, keepdim=True).values
        _, fit = match(shift)
        if best_shift is None:
            best_shift, best_fit = shift, fit
        else:
            better = fit < best_fit
            best_shift = torch.where(better, shift, best_shift)
            best_fit = torch.where(better, fit, best_fit)
    best_off, _ = match(best_shift, src_all)
    return best_off if at_prev else -best_off


def _kdtree_nearest_np(dst: Tensor, dst_real: Tensor | None):
    """On the CPU: a function (B, n, 3) numpy points -> (distance (B, n) float64, index (B, n) int64) of their
    nearest real row of ``dst``, from one KD-tree per sample (scipy), the same answer as the dense distance
    matrix, far cheaper. A point with a NaN coordinate gets distance NaN and index 0, as the dense path."""
    from scipy.spatial import cKDTree

    dst_np = dst.detach().numpy().astype(np.float64)
    real_np = None if dst_real is None else dst_real.numpy()
    trees = []
    for i in range(dst_np.shape[0]):
        rows = np.arange(dst_np.shape[1]) if real_np is None else np.flatnonzero(real_np[i])
        if rows.size == 0:
            rows = np.arange(dst_np.shape[1])  # no real point at all: every row, as the dense path's inf would give
        trees.append((cKDTree(dst_np[i, rows]), rows))

    def nearest(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = pts.astype(np.float64)
        d = np.empty(p.shape[:2])
        idx = np.empty(p.shape[:2], dtype=np.int64)
        for i, (tree, rows) in enumerate(trees):
            ok = np.isfinite(p[i]).all(axis=1)  # a NaN shift (no real point to match) stays NaN, as the dense path
            d[i], idx[i] = np.nan, 0
            if ok.all():
                di, ii = tree.query(p[i])
                d[i], idx[i] = di, rows[ii]
            elif ok.any():
                di, ii = tree.query(p[i][ok])
                d[i][ok], idx[i][ok] = di, rows[ii]
        return d, idx

    return nearest


def _kdtree_nearest(nearest_np):
    """A :func:`_kdtree_nearest_np` function on tensors: (B, n, 3) points -> (distance, index), each (B, n, 1)."""

    def nearest(pts: Tensor) -> tuple[Tensor, Tensor]:
        d, idx = nearest_np(pts.detach().numpy())
        return (torch.from_numpy(d).to(pts.dtype)[..., None], torch.from_numpy(idx)[..., None])

    return nearest


#: Run the ``align`` search of :func:`cloud_motion` on the CPU in numpy (:func:`_aligned_offsets_cpu`); False keeps the
#: torch loop, the reference the tests compare it with.
_ALIGNED_IN_NUMPY = True


def _nanmedian_rows(x: np.ndarray) -> np.ndarray:
    """``torch.nanmedian(x, dim=1, keepdim=True).values`` in numpy: (B, n, C) -> (B, 1, C), the lower of the two
    middle non-NaN values (torch's rule, where numpy's ``nanmedian`` averages them), NaN where all are NaN."""
    count = (~np.isnan(x)).sum(axis=1, keepdims=True)
    pick = np.take_along_axis(np.sort(x, axis=1), np.maximum(count - 1, 0) // 2, axis=1)  # NaNs sort last
    return np.where(count > 0, pick, np.nan).astype(x.dtype, copy=False)


def _aligned_offsets_cpu(
    src: Tensor, src_real: Tensor | None, src_all: Tensor, dst: Tensor, centroid: Tensor, nearest
) -> Tensor:
    """The ``align`` branch of :func:`cloud_motion` on the CPU, in numpy: the same two starts, refinements,
    medians and choice, operation for operation in the input dtype (so the offsets are bitwise those of the
    torch code, ``tests/model/test_inference_fast_path.py``), without ~15 numpy <-> torch round trips and
    torch dispatches per KD-tree query.

    Args:
        src: (B, n, 3) searched rows; src_real: (B, n) bool or None; src_all: (B, N, 3) every row of the cloud.
        dst: (B, m, 3) the other cloud's leading rows; centroid: (B, 3) the centroid shift start.
        nearest: :func:`_kdtree_nearest_np` of ``dst``.

    Returns:
        (B, N, 3) offsets NN(p + s) - p at every row of ``src_all``.
    """
    s, d, s_all = src.detach().numpy(), dst.detach().numpy(), src_all.detach().numpy()
    real = None if src_real is None else src_real.numpy()[..., None]  # (B, n, 1)
    batch = np.arange(s.shape[0])[:, None]
    # A refinement that has converged asks for the shift it was given, and both starts often converge to the
    # same shift: a KD-tree answer is a function of the shift, so a repeated one is looked up, not recomputed.
    seen: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def match(shift: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist, idx = nearest(pts + shift)
        return d[batch, idx] - pts, dist.astype(s.dtype)[..., None]

    def match_searched(shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = shift.tobytes()
        if key not in seen:
            seen[key] = match(shift, s)
        return seen[key]

    best_shift = best_fit = None
    for shift in (np.zeros_like(s[:, :1]), centroid.detach().numpy()[:, None, :]):
        for _ in range(2):
            off, _ = match_searched(shift)
            shift = _nanmedian_rows(off if real is None else np.where(real, off, np.nan))
        _, dist = match_searched(shift)
        fit = _nanmedian_rows(dist if real is None else np.where(real, dist, np.nan))
        if best_shift is None:
            best_shift, best_fit = shift, fit
        else:
            better = fit < best_fit
            best_shift = np.where(better, shift, best_shift)
            best_fit = np.where(better, fit, best_fit)
    best_off, _ = match(best_shift, s_all)
    return torch.from_numpy(best_off)


#: Rows of a cloud the aligned cue's shift is estimated on: a cloud with more real rows than this is searched on
#: this many evenly spaced ones (the shift is a median over them; the output still matches every row).
SHIFT_SEARCH_ROWS = 256


def _search_rows(cloud: Tensor, real: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """The rows the shift is estimated on: all of them up to SHIFT_SEARCH_ROWS, else evenly spaced real-range
    rows per sample (a sample with at most SHIFT_SEARCH_ROWS real-range rows keeps exactly its own)."""
    b, n = cloud.shape[:2]
    if n <= SHIFT_SEARCH_ROWS:
        return cloud, real
    if real is None:
        span = torch.full((b,), n, device=cloud.device)
    else:
        last = torch.where(real, torch.arange(n, device=cloud.device)[None, :], -1).max(dim=1).values
        span = last + 1
    rows = torch.arange(SHIFT_SEARCH_ROWS, device=cloud.device)[None, :]
    spaced = (rows * span[:, None]) // SHIFT_SEARCH_ROWS
    idx = torch.where(span[:, None] <= SHIFT_SEARCH_ROWS, rows, spaced)
    sub = gather_points(cloud, idx)
    sub_real = torch.gather(real, 1, idx) if real is not None else None
    return sub, sub_real


def _leading_real(cloud: Tensor, real: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """``cloud`` and ``real`` cut after the batch's last real row (unchanged when every row may be real)."""
    if real is None:
        return cloud, real
    rows = torch.nonzero(real.any(dim=0))
    m = int(rows.max()) + 1 if rows.numel() else 1
    return cloud[:, :m], real[:, :m]


class ObservationEncoder(nn.Module):
    """g_phi: previous and current object clouds plus queries -> :class:`Conditioning` (Eq. 5)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.width
        self.backbone = PointNet2Backbone(
            cfg.sa_points, cfg.sa_radii, cfg.sa_samples, cfg.sa_mlp, c, point_features=3 if cfg.motion_scale_m > 0 else 0
        )
        self.pos_scale = float(cfg.position_scale_m) if cfg.position_scale_m else float(cfg.sa_radii[-1]) * 4.0
        self.pos_embed = nn.Sequential(nn.Linear(3, c), nn.GELU(), nn.Linear(c, c))
        # Token types: 0 = P_{t-1}, 1 = P_t, 2 = query. Lets attention tell the two frames apart (motion).
        self.type_embed = nn.Parameter(torch.zeros(3, c))
        nn.init.normal_(self.type_embed, std=0.02)
        self.norm = nn.LayerNorm(c)
        self.state_embed: nn.Embedding | None = None
        if cfg.query_flag:
            self.state_embed = nn.Embedding(3, c)
            nn.init.normal_(self.state_embed.weight, std=0.02)

    def forward(
        self,
        cloud_prev: Tensor,
        cloud_now: Tensor,
        queries: Tensor,
        *,
        real_prev: Tensor | None = None,
        real_now: Tensor | None = None,
        query_visible: Tensor | None = None,
        query_known: Tensor | None = None,
    ) -> Conditioning:
        """Encode one observation (Eq. 5).

        Args:
            cloud_prev: (B, N, 3) P_{t-1}, metres, object frame.
            cloud_now: (B, N, 3) P_t, metres, object frame.
            queries: (B, K, 3) Q_t, metres, object frame (a hidden query at its last known position).
            real_prev, real_now: (B, N) bool, the real rows of each cloud (:func:`real_mask` of the
                point count; rows beyond repeat real ones, and patch masking's refills are not real);
                None: every row. Only the ``aligned`` motion features use them.
            query_visible: (B, K) v_t in {0, 1}; None: every query visible.
            query_known: (B, K) in {0, 1}, 0 for a query never seen so far; None: every query known.
                Used per ``ModelConfig.query_state``.

        Returns:
            :class:`Conditioning` with query features (B, K, C) and tokens (B, 2 * N' + K, C).
        """
        b, n = cloud_now.shape[:2]
        k = queries.shape[1]
        clouds = torch.cat([cloud_prev, cloud_now], dim=0)  # one backbone pass for both frames
        motion = None
        if self.cfg.motion_scale_m > 0:
            if self.cfg.motion_cue == "aligned":
                kw = {"real_prev": real_prev, "real_now": real_now, "align": True}
            else:
                kw = {}
            motion = torch.cat(
                [cloud_motion(cloud_prev, cloud_now, **kw), cloud_motion(cloud_prev, cloud_now, at_prev=False, **kw)]
            )
            motion = motion / self.cfg.motion_scale_m
        xyzs, levels, first_idx = self.backbone.abstract(clouds, motion)
        i_near, w = knn_weights(queries, cloud_now, k=self.cfg.query_knn)  # (B, K, k) neighbours in P_t

        n_tok = self.cfg.cloud_tokens
        if n_tok == 0 or n_tok >= n:
            feats = self.backbone.propagate(xyzs, levels)  # (2B, N, C)
            tok_xyz, tok_feat = clouds, feats
            q_feat = interpolate(gather_points(feats[b:], i_near), w)
        else:
            # Only the token points and the queries' neighbours need per-point features: propagate the
            # last level there alone (exactly the rows the full propagation would give, far cheaper).
            if n_tok == first_idx.shape[1]:
                idx = first_idx  # the first SA level already ran FPS with this many centres
            else:
                idx = farthest_point_sample(clouds, n_tok)
            q_idx = i_near.reshape(b, -1)  # (B, K*k); the P_{t-1} half reuses it to keep one batched call
            sub = self.backbone.propagate(xyzs, levels, torch.cat([idx, torch.cat([q_idx, q_idx])], dim=1))
            tok_xyz, tok_feat = gather_points(clouds, idx), sub[:, :n_tok]
            q_feat = interpolate(sub[b:, n_tok:].reshape(b, k, i_near.shape[-1], -1), w)
        q_feat = q_feat + self.pos_embed(queries / self.pos_scale)
        known = None if query_known is None else query_known > 0.5
        if self.state_embed is not None:
            # 0 visible, 1 held at its last known position, 2 never seen (position unknown).
            vis = torch.ones_like(queries[..., 0], dtype=torch.bool) if query_visible is None else query_visible > 0.5
            kn = torch.ones_like(vis) if known is None else known
            state = torch.where(vis & kn, 0, torch.where(kn, 1, 2))
            q_feat = q_feat + self.state_embed(state)

        tok = tok_feat + self.pos_embed(tok_xyz / self.pos_scale)
        prev_tok = tok[:b] + self.type_embed[0]
        now_tok = tok[b:] + self.type_embed[1]
        q_tok = q_feat + self.type_embed[2]
        tokens = self.norm(torch.cat([prev_tok, now_tok, q_tok], dim=1))
        q_mask = t_mask = None
        if self.cfg.query_mask and known is not None:
            # A sample without any known query keeps them all (an all-False key mask has no softmax).
            q_mask = known | ~known.any(dim=1, keepdim=True)
            t_mask = torch.cat([torch.ones_like(tokens[:, : tokens.shape[1] - k, 0], dtype=torch.bool), q_mask], dim=1)
        return Conditioning(query_features=q_feat, tokens=tokens, query_key_mask=q_mask, token_key_mask=t_mask)
