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
    """

    query_features: Tensor
    tokens: Tensor


def cloud_motion(cloud_prev: Tensor, cloud_now: Tensor, *, at_prev: bool = True) -> Tensor:
    """Nearest-neighbour motion P_{t-1} -> P_t at each point of one cloud, metres, object frame.

    Args:
        cloud_prev, cloud_now: (B, N, 3) P_{t-1} and P_t (padding rows repeat real points, so they get
            the motion of the point they repeat).
        at_prev: True: for each p in P_{t-1}, NN_{P_t}(p) - p; False: for each p in P_t, p - NN_{P_{t-1}}(p).

    Returns:
        (B, N, 3) forward displacements; zero wherever the two clouds coincide (a static object).
    """
    src, dst = (cloud_prev, cloud_now) if at_prev else (cloud_now, cloud_prev)
    nn_idx = torch.cdist(src, dst).argmin(dim=-1, keepdim=True)  # (B, N, 1)
    offset = gather_points(dst, nn_idx)[:, :, 0] - src
    return offset if at_prev else -offset


class ObservationEncoder(nn.Module):
    """g_phi: previous and current object clouds plus queries -> :class:`Conditioning` (Eq. 5)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.width
        self.backbone = PointNet2Backbone(
            cfg.sa_points, cfg.sa_radii, cfg.sa_samples, cfg.sa_mlp, c, point_features=3 if cfg.motion_scale_m > 0 else 0
        )
        self.pos_scale = float(cfg.sa_radii[-1]) * 4.0
        self.pos_embed = nn.Sequential(nn.Linear(3, c), nn.GELU(), nn.Linear(c, c))
        # Token types: 0 = P_{t-1}, 1 = P_t, 2 = query. Lets attention tell the two frames apart (motion).
        self.type_embed = nn.Parameter(torch.zeros(3, c))
        nn.init.normal_(self.type_embed, std=0.02)
        self.norm = nn.LayerNorm(c)

    def forward(self, cloud_prev: Tensor, cloud_now: Tensor, queries: Tensor) -> Conditioning:
        """Encode one observation (Eq. 5).

        Args:
            cloud_prev: (B, N, 3) P_{t-1}, metres, object frame.
            cloud_now: (B, N, 3) P_t, metres, object frame.
            queries: (B, K, 3) Q_t, metres, object frame.

        Returns:
            :class:`Conditioning` with query features (B, K, C) and tokens (B, 2 * N' + K, C).
        """
        b, n = cloud_now.shape[:2]
        k = queries.shape[1]
        clouds = torch.cat([cloud_prev, cloud_now], dim=0)  # one backbone pass for both frames
        motion = None
        if self.cfg.motion_scale_m > 0:
            motion = torch.cat([cloud_motion(cloud_prev, cloud_now), cloud_motion(cloud_prev, cloud_now, at_prev=False)])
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

        tok = tok_feat + self.pos_embed(tok_xyz / self.pos_scale)
        prev_tok = tok[:b] + self.type_embed[0]
        now_tok = tok[b:] + self.type_embed[1]
        q_tok = q_feat + self.type_embed[2]
        tokens = self.norm(torch.cat([prev_tok, now_tok, q_tok], dim=1))
        return Conditioning(query_features=q_feat, tokens=tokens)
