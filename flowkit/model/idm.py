"""The inverse dynamics model of the SurgFlow+IDM baseline: (proprio state, contact flow over H) -> an action chunk.

SurgFlow+IDM keeps SurgFlow's predicted object flow and contact and replaces the contact-weighted optimiser
(:mod:`flowkit.control`, Eqs. 10-11) by a model trained on the simulator's recorded actions (the paper's baselines
paragraph; Du et al. 2023, He et al. 2025). Its parts, small enough to train on CPU:

- :class:`QueryPooling`: a per-query MLP on ``[q_k, flow_k (H, 3), contact_k (H,)]`` (object frame, metres,
  divided by ``position_scale_m`` / ``flow_scale_m``), pooled over the valid queries two ways, permutation
  invariantly: a contact-weighted mean (weights ``mean_h contact_kh``, so *where* the contact is shapes the
  feature) and a max; an invalid query changes nothing.
- an MLP head (plus a linear path beside it) on ``[contact-weighted feature, max feature, normalised state]`` that
  regresses the chunk.

Output: the next ``H_a`` actions as **deltas from the current state**, ``action[t + j] - state[t]`` per dimension
of ``observation.state``'s layout (per arm ``x, y, z`` m, ``qx, qy, qz, qw``, ``jaw`` rad). Training and deploy
both add the current state back (:meth:`InverseDynamicsModel.actions`); the quaternion delta is component-wise
(the dataset keeps quaternion signs continuous) and is renormalised by the deploy policy. State and deltas are
min-max normalised to [-1, 1] (:class:`~flowkit.model.dp3.MinMaxNormalizer`, per dimension, per step for the
deltas; :meth:`InverseDynamicsModel.state_input` for the state's constant dimensions); the loss is the MSE of the normalised deltas (deterministic regression, the usual IDM).

Shapes: B batch, K queries, H contact-flow horizon, S state size (8 per arm), H_a the chunk length.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from flowkit.model.config import Config, _check
from flowkit.model.dp3 import MinMaxNormalizer


@dataclass(frozen=True, kw_only=True)
class IDMConfig(Config):
    """The inverse dynamics model's sizes."""

    horizon: int = 16
    """H_a, actions per predicted chunk (one per recorded frame)."""
    n_act: int = 4
    """Actions of a chunk executed before replanning (the first ``n_act``)."""
    query_dims: tuple[int, ...] = (128, 128)
    """Widths of the per-query MLP (its last width is the pooled feature's size)."""
    hidden: int = 256
    """Width of the head MLP."""
    depth: int = 2
    """Hidden layers of the head MLP."""
    position_scale_m: float = 0.05
    """Query positions (metres, object frame) are divided by this before the per-query MLP."""
    flow_scale_m: float = 0.01
    """Flow displacements (metres) are divided by this before the per-query MLP."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.horizon >= 1, c, "horizon", self.horizon, "use >= 1")
        _check(1 <= self.n_act <= self.horizon, c, "n_act", self.n_act, f"use 1..horizon ({self.horizon})")
        _check(len(self.query_dims) >= 1 and all(d >= 1 for d in self.query_dims), c, "query_dims",
               self.query_dims, "give positive widths, e.g. [128, 128]")
        _check(self.hidden >= 1 and self.depth >= 1, c, "hidden/depth", (self.hidden, self.depth), "use >= 1")
        _check(self.position_scale_m > 0, c, "position_scale_m", self.position_scale_m, "use metres > 0")
        _check(self.flow_scale_m > 0, c, "flow_scale_m", self.flow_scale_m, "use metres > 0")


class QueryPooling(nn.Module):
    """Per-query MLP on ``[q, flow, contact]`` then a contact-weighted mean and a max over the valid queries."""

    def __init__(self, flow_horizon: int, dims: tuple[int, ...] = (128, 128)):
        super().__init__()
        layers: list[nn.Module] = []
        d_in = 3 + 4 * int(flow_horizon)
        for d in dims:
            layers += [nn.Linear(d_in, d), nn.ReLU()]
            d_in = d
        self.mlp = nn.Sequential(*layers[:-1])  # the last layer linear: the weighted mean can carry the flow itself
        self.feature_dim = 2 * d_in

    def forward(self, queries: torch.Tensor, flow: torch.Tensor, contact: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """queries: (B, K, 3) scaled positions; flow: (B, K, H, 3) scaled; contact: (B, K, H) in [0, 1];
        valid: (B, K) {0, 1} -> (B, 2 C) [contact-weighted mean, max] (zeros where no query is valid)."""
        b, k = queries.shape[:2]
        x = torch.cat([queries, flow.reshape(b, k, -1), contact.reshape(b, k, -1)], dim=-1)
        h = self.mlp(x)  # (B, K, C)
        v = valid.to(h.dtype)
        w = contact.mean(dim=-1) * v  # (B, K): how much each query is in contact over the horizon
        # a frame without contact falls back to the plain mean of its valid queries
        w = torch.where(w.sum(1, keepdim=True) > 1e-6, w, v)
        mean = (w[..., None] * h).sum(1) / w.sum(1, keepdim=True).clamp(min=1e-6)
        mx = h.masked_fill(v[..., None] < 0.5, float("-inf")).max(dim=1).values
        mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
        return torch.cat([mean, mx], dim=-1)


class InverseDynamicsModel(nn.Module):
    """(state s_t, contact flow Y_t) -> the chunk ``action[t : t + H_a]`` (regressed as deltas from s_t)."""

    def __init__(self, cfg: IDMConfig, flow_horizon: int, state_dim: int, action_dim: int, *, state_low,
                 state_high, delta_low, delta_high):
        super().__init__()
        self.cfg, self.flow_horizon = cfg, int(flow_horizon)
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.pool = QueryPooling(self.flow_horizon, tuple(cfg.query_dims))
        layers: list[nn.Module] = []
        d_in = self.pool.feature_dim + self.state_dim
        for _ in range(cfg.depth):
            layers += [nn.Linear(d_in, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.ReLU()]
            d_in = cfg.hidden
        layers.append(nn.Linear(d_in, cfg.horizon * self.action_dim))
        self.head = nn.Sequential(*layers)
        # a linear path beside the MLP: an IDM close to linear in the flow (small motions) is learnt in few steps
        self.skip = nn.Linear(self.pool.feature_dim + self.state_dim, cfg.horizon * self.action_dim)
        self.state_norm = MinMaxNormalizer(state_low, state_high)
        self.delta_norm = MinMaxNormalizer(delta_low, delta_high)  # (H_a, D) per step and dimension

    def forward(self, state: torch.Tensor, queries_m: torch.Tensor, flow_m: torch.Tensor, contact: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """state: (B, S) raw; queries_m: (B, K, 3); flow_m: (B, K, H, 3) metres, object frame; contact: (B, K, H);
        valid: (B, K) -> (B, H_a, D) normalised deltas."""
        if flow_m.shape[2] != self.flow_horizon:
            raise ValueError(f"IDM trained on contact flow over H = {self.flow_horizon}, got H = {flow_m.shape[2]}")
        f = self.pool(queries_m / self.cfg.position_scale_m, flow_m / self.cfg.flow_scale_m, contact, valid)
        x = torch.cat([f, self.state_input(state)], dim=-1)
        out = self.head(x) + self.skip(x)
        return out.reshape(-1, self.cfg.horizon, self.action_dim)

    def state_input(self, state: torch.Tensor) -> torch.Tensor:
        """(B, S) raw state -> the head's normalised state: a dimension constant in training (an arm that never
        moved) is 0 whatever its live value, the others are clamped to [-3, 3] (a live state far outside the
        recorded range must not dominate the feature)."""
        moved = (self.state_norm.high - self.state_norm.low) > 1e-5
        return torch.where(moved, self.state_norm.normalize(state).clamp(-3.0, 3.0), torch.zeros_like(state))

    def loss(self, state: torch.Tensor, queries_m: torch.Tensor, flow_m: torch.Tensor, contact: torch.Tensor,
             valid: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """MSE of the normalised deltas; actions: (B, H_a, D) raw absolute actions (the dataset's ``action``)."""
        target = self.delta_norm.normalize(actions - state[:, None, :])
        return torch.mean((self(state, queries_m, flow_m, contact, valid) - target) ** 2)

    @torch.inference_mode()
    def actions(self, state: torch.Tensor, queries_m: torch.Tensor, flow_m: torch.Tensor, contact: torch.Tensor,
                valid: torch.Tensor) -> torch.Tensor:
        """(B, H_a, D) raw absolute actions: the current state plus the predicted deltas."""
        return state[:, None, :] + self.delta_norm.unnormalize(self(state, queries_m, flow_m, contact, valid))
