"""PointNet++ in plain PyTorch (Qi et al., 2017): the shared backbone of the observation encoder g_phi.

Farthest point sampling, ball query, grouping, shared MLPs with max pooling (set abstraction) and
inverse-distance feature propagation back to every input point. No custom CUDA ops: everything is batched
tensor code, so it runs on the CPU and under DDP unchanged (farthest point sampling, a loop, runs in numpy on
the CPU, where it gives the same indices several times faster).
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import Tensor, nn


def farthest_point_sample(points: Tensor, m: int) -> Tensor:
    """Indices of ``m`` farthest-point samples.

    Args:
        points: (B, N, 3) positions.
        m: samples to keep (``m <= N``).

    Returns:
        (B, m) int64 indices into N. Deterministic: starts from point 0 of every cloud.
    """
    n = points.shape[1]
    if m > n:
        raise ValueError(f"farthest_point_sample: cannot pick {m} samples from {n} points")
    if points.device.type == "cpu" and points.shape[-1] == 3 and points.dtype in (torch.float32, torch.float64):
        return _farthest_point_sample_cpu(points, m)
    return _farthest_point_sample_torch(points, m)


def _farthest_point_sample_torch(points: Tensor, m: int) -> Tensor:
    """The batched torch loop of :func:`farthest_point_sample` (any device; the reference of the CPU path)."""
    b, n, _ = points.shape
    idx = torch.zeros(b, m, dtype=torch.long, device=points.device)
    dist = torch.full((b, n), float("inf"), dtype=points.dtype, device=points.device)
    farthest = torch.zeros(b, dtype=torch.long, device=points.device)
    batch = torch.arange(b, device=points.device)
    for i in range(m):
        idx[:, i] = farthest
        centre = points[batch, farthest].unsqueeze(1)  # (B, 1, 3)
        dist = torch.minimum(dist, ((points - centre) ** 2).sum(-1))
        farthest = dist.argmax(-1)
    return idx


def _farthest_point_sample_cpu(points: Tensor, m: int) -> Tensor:
    """:func:`farthest_point_sample` on the CPU: the same loop in numpy over one coordinate plane at a time.

    Each of the ``m`` iterations is a handful of in-place numpy calls instead of ~8 torch dispatches (the torch
    loop is dispatch-bound at these sizes: ~4x slower for 2 x 1024 -> 128 points). The squared distance is
    summed in the torch loop's order, ``(dx^2 + dy^2) + dz^2`` in the input dtype, and ``argmax`` takes the
    first maximum in both, so the indices are identical (``tests/model/test_inference_fast_path.py``).
    """
    p = points.detach().numpy()
    b, n, _ = p.shape
    planes = np.ascontiguousarray(np.moveaxis(p, -1, 0))  # (3, B, N): x, y, z planes
    flat = planes.reshape(3, b * n)
    offset = np.arange(b) * n
    idx = np.zeros((b, m), dtype=np.int64)
    dist = np.full((b, n), np.inf, dtype=p.dtype)
    diff, d2 = np.empty_like(planes), np.empty_like(dist)
    farthest = np.zeros(b, dtype=np.int64)
    for i in range(m):
        idx[:, i] = farthest
        np.subtract(planes, flat[:, farthest + offset][:, :, None], out=diff)
        diff *= diff
        np.add(diff[0], diff[1], out=d2)
        d2 += diff[2]
        np.minimum(dist, d2, out=dist)
        farthest = dist.argmax(-1)
    return torch.from_numpy(idx)


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """``x[b, idx[b, ...]]``: x (B, N, C), idx (B, *S) with entries in [0, N) -> (B, *S, C)."""
    b, n, c = x.shape
    # Rows of the flattened (B * N, C) array: index_select copies whole rows, 5-15x faster on the CPU than
    # torch.gather with an index expanded over C (the same values; the encoder gathers ~15 times per call).
    flat = (idx.reshape(b, -1) + n * torch.arange(b, device=idx.device)[:, None]).reshape(-1)
    return x.reshape(b * n, c).index_select(0, flat).reshape(*idx.shape, c)


def ball_query(points: Tensor, centres: Tensor, radius: float, k: int) -> Tensor:
    """Up to ``k`` neighbours of each centre within ``radius``, padded with the nearest neighbour.

    Args:
        points: (B, N, 3); centres: (B, M, 3); radius in the points' unit; k neighbours.

    Returns:
        (B, M, k) int64 indices into N. A centre with no point inside the ball gets its nearest point
        repeated (so a sparse region never reads garbage).
    """
    d2 = torch.cdist(centres, points).square()  # (B, M, N)
    n = points.shape[1]
    k_eff = min(k, n)
    # The k nearest candidates, then out-of-ball ones replaced by the nearest (always index 0 here).
    d_near, i_near = torch.topk(d2, k_eff, dim=-1, largest=False)  # sorted ascending
    outside = d_near > radius * radius
    i_near = torch.where(outside, i_near[..., :1].expand_as(i_near), i_near)
    if k_eff < k:
        i_near = torch.cat([i_near, i_near[..., :1].expand(-1, -1, k - k_eff)], dim=-1)
    return i_near


def knn_weights(xyz_target: Tensor, xyz_source: Tensor, k: int = 3, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest sources of each target and their normalized inverse-squared-distance weights.

    Args:
        xyz_target: (B, M, 3); xyz_source: (B, S, 3).

    Returns:
        indices (B, M, k') into S and weights (B, M, k') summing to 1, k' = min(k, S).
    """
    k = min(k, xyz_source.shape[1])
    d2 = torch.cdist(xyz_target, xyz_source).square()
    d_near, i_near = torch.topk(d2, k, dim=-1, largest=False)  # (B, M, k)
    w = 1.0 / (d_near + eps)
    return i_near, w / w.sum(-1, keepdim=True)


def interpolate(feat_neighbours: Tensor, weights: Tensor) -> Tensor:
    """Weighted sum over the neighbour axis: (B, M, k, C), (B, M, k) -> (B, M, C)."""
    return (weights.unsqueeze(-1) * feat_neighbours).sum(-2)


def three_nn_interpolate(
    xyz_target: Tensor, xyz_source: Tensor, feat_source: Tensor, k: int = 3, eps: float = 1e-8
) -> Tensor:
    """Inverse-distance interpolation of source features at target positions from ``k`` nearest sources.

    Args:
        xyz_target: (B, M, 3); xyz_source: (B, S, 3); feat_source: (B, S, C); k neighbours.

    Returns:
        (B, M, C) interpolated features.
    """
    i_near, w = knn_weights(xyz_target, xyz_source, k, eps)
    return interpolate(gather_points(feat_source, i_near), w)


class SharedMLP(nn.Sequential):
    """Per-point MLP (Linear + LayerNorm + GELU) applied on the last axis."""

    def __init__(self, dims: list[int]):
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.GELU()]
        super().__init__(*layers)


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction level: FPS centres, ball-query groups, shared MLP, max pool."""

    def __init__(self, npoint: int, radius: float, nsample: int, in_dim: int, out_dim: int):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = SharedMLP([in_dim + 3, out_dim, out_dim])

    def forward(self, xyz: Tensor, feat: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """xyz (B, N, 3), feat (B, N, C_in) or None -> centres (B, M, 3), features (B, M, C_out), idx (B, M)."""
        m = min(self.npoint, xyz.shape[1])
        centre_idx = farthest_point_sample(xyz, m)
        centres = gather_points(xyz, centre_idx)
        group_idx = ball_query(xyz, centres, self.radius, self.nsample)  # (B, M, S)
        # Relative offsets in units of the radius keep the MLP input O(1) at any object scale.
        rel = (gather_points(xyz, group_idx) - centres.unsqueeze(2)) / self.radius
        grouped = rel if feat is None else torch.cat([rel, gather_points(feat, group_idx)], dim=-1)
        return centres, self.mlp(grouped).amax(dim=2), centre_idx


class FeaturePropagation(nn.Module):
    """PointNet++ feature propagation: interpolate coarse features to finer points, fuse the skip features."""

    def __init__(self, coarse_dim: int, skip_dim: int, out_dim: int):
        super().__init__()
        self.mlp = SharedMLP([coarse_dim + skip_dim, out_dim])

    def forward(self, xyz_fine: Tensor, xyz_coarse: Tensor, feat_coarse: Tensor, skip: Tensor) -> Tensor:
        """(B, Nf, 3), (B, Nc, 3), (B, Nc, Cc), skip (B, Nf, Cs) -> (B, Nf, C_out)."""
        up = three_nn_interpolate(xyz_fine, xyz_coarse, feat_coarse)
        return self.mlp(torch.cat([up, skip], dim=-1))


class PointNet2Backbone(nn.Module):
    """Set abstraction down to ``sa_points[-1]`` centres, then feature propagation back to every point.

    ``forward(xyz (B, N, 3)) -> (B, N, width)`` per-point features z^pc. The FPS indices of the first
    level are returned as well so callers can keep a downsampled token set without another FPS.

    The last propagation level is pointwise (each point's output depends only on its position, its skip
    feature and the coarser level), so :meth:`propagate` can evaluate it at a subset of the points and
    give exactly the rows the full output would have there; the encoder uses this when it needs only a
    few hundred of the N per-point features.
    """

    def __init__(
        self,
        sa_points: tuple[int, ...],
        sa_radii: tuple[float, ...],
        sa_samples: tuple[int, ...],
        sa_mlp: tuple[int, ...],
        width: int,
        point_features: int = 0,
    ):
        super().__init__()
        self.point_features = point_features
        self.point_embed = SharedMLP([3 + point_features, sa_mlp[0] // 2])
        dims = [sa_mlp[0] // 2, *sa_mlp]
        self.sa = nn.ModuleList(
            SetAbstraction(p, r, s, dims[i], dims[i + 1])
            for i, (p, r, s) in enumerate(zip(sa_points, sa_radii, sa_samples))
        )
        self.fp = nn.ModuleList()
        for i in reversed(range(len(sa_points))):
            coarse = dims[i + 1] if i == len(sa_points) - 1 else width
            self.fp.append(FeaturePropagation(coarse, dims[i], width))
        self.scale = float(sa_radii[-1]) * 4.0

    def abstract(self, xyz: Tensor, point_feat: Tensor | None = None) -> tuple[list[Tensor], list[Tensor], Tensor]:
        """The set-abstraction pass: per-level positions and features (level 0 = the input points) and
        the first level's FPS indices (B, M1).

        ``point_feat`` (B, N, point_features) are extra per-point inputs (e.g. motion), required exactly
        when the backbone was built with ``point_features > 0``.
        """
        if (point_feat is None) != (self.point_features == 0):
            raise ValueError(f"backbone built with point_features={self.point_features}; "
                             f"got point_feat {None if point_feat is None else tuple(point_feat.shape)}")
        x = xyz / self.scale
        feats = [self.point_embed(x if point_feat is None else torch.cat([x, point_feat], dim=-1))]
        xyzs = [xyz]
        first_idx: Tensor | None = None
        for sa in self.sa:
            c, f, idx = sa(xyzs[-1], feats[-1])
            if first_idx is None:
                first_idx = idx
            xyzs.append(c)
            feats.append(f)
        assert first_idx is not None
        return xyzs, feats, first_idx

    def propagate(self, xyzs: list[Tensor], feats: list[Tensor], at: Tensor | None = None) -> Tensor:
        """Feature propagation back to the input points: (B, N, width), or (B, M, width) at the input
        points ``at`` (B, M) only (identical to gathering those rows of the full output)."""
        x = feats[-1]
        for j, fp in enumerate(self.fp):
            i = len(self.sa) - 1 - j  # finer level index
            fine, skip = xyzs[i], feats[i]
            if i == 0 and at is not None:
                fine, skip = gather_points(fine, at), gather_points(skip, at)
            x = fp(fine, xyzs[i + 1], x, skip)
        return x

    def forward(self, xyz: Tensor, point_feat: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """xyz (B, N, 3) metres (and the optional extra inputs of :meth:`abstract`) -> (features
        (B, N, width), first-level FPS indices (B, M1))."""
        xyzs, feats, first_idx = self.abstract(xyz, point_feat)
        return self.propagate(xyzs, feats), first_idx


__all__ = [
    "FeaturePropagation",
    "PointNet2Backbone",
    "SetAbstraction",
    "ball_query",
    "farthest_point_sample",
    "gather_points",
    "interpolate",
    "knn_weights",
    "three_nn_interpolate",
]
