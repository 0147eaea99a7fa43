"""Velocity field v_theta: a DiT with adaLN-Zero over one token per query (Sec. "Network Architectures").

Each query token is ``Linear(flatten(Y^tau_i) (4H)) + z^q_i``. A block applies, each with its own
adaLN-Zero shift/scale/gate from the tau embedding: self-attention across the K query tokens,
cross-attention from the query tokens to the conditioning tokens z_t, and an MLP. Cross-attention (rather
than joint attention over queries and z_t) keeps the cost linear in the number of cloud tokens and lets
the keys/values of z_t be computed once per observation and reused by every Euler step (Eq. 9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flowkit.model.config import ModelConfig
from flowkit.model.encoder import Conditioning

KVCache = list[tuple[Tensor, Tensor]]


@dataclass
class TimeModulation:
    """The adaLN-Zero modulations of one or more flow times tau, for every block and the head.

    They depend on tau alone (not on the observation), so fixed-step Euler computes those of all its
    steps in one batched call before integrating (Eq. 9).

    Attributes:
        blocks: per DiT block, (T, 9C) shift/scale/gate of its three sub-layers.
        final: (T, 2C) shift/scale of the head's layer norm.
    """

    blocks: list[Tensor]
    final: Tensor

    def at(self, i: int) -> TimeModulation:
        """The modulation of row ``i`` as a batch of one (broadcasts over any batch)."""
        return TimeModulation([m[i : i + 1] for m in self.blocks], self.final[i : i + 1])


def timestep_embedding(tau: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding of flow-matching time: tau (B,) in [0, 1] -> (B, dim).

    tau is scaled by 1000 so the frequencies match DiT's integer-timestep embedding.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=tau.device) / half)
    args = (tau.float() * 1000.0)[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class Attention(nn.Module):
    """Multi-head attention with fused ``F.scaled_dot_product_attention``; keys/values may be precomputed."""

    def __init__(self, width: int, num_heads: int, cross: bool):
        super().__init__()
        self.h = num_heads
        self.cross = cross
        if cross:
            self.q = nn.Linear(width, width)
            self.kv = nn.Linear(width, 2 * width)
        else:
            self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def _split(self, x: Tensor) -> Tensor:  # (B, T, C) -> (B, h, T, C/h)
        b, t, c = x.shape
        return x.view(b, t, self.h, c // self.h).transpose(1, 2)

    def key_values(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-attention keys and values of the conditioning tokens: (B, T, C) -> 2 x (B, h, T, C/h)."""
        k, v = self.kv(context).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor] | None = None, key_mask: Tensor | None = None) -> Tensor:
        """x (B, K, C) -> (B, K, C); ``kv`` from :meth:`key_values` for cross-attention; ``key_mask``
        (B, T_keys) bool, False for keys no query may attend to (None: all)."""
        b, k_len, c = x.shape
        if self.cross:
            assert kv is not None
            q, (k, v) = self._split(self.q(x)), kv
        else:
            q, k, v = (self._split(t) for t in self.qkv(x).chunk(3, dim=-1))
        mask = None if key_mask is None else key_mask[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, k_len, c))


class DiTBlock(nn.Module):
    """Self-attention over queries, cross-attention to z_t and an MLP, each gated by adaLN-Zero on tau."""

    def __init__(self, width: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(width, num_heads, cross=False)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(width, num_heads, cross=True)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        # adaLN-Zero: the modulation starts at zero so every block starts as the identity.
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(
        self, x: Tensor, mod: Tensor, kv: tuple[Tensor, Tensor],
        query_mask: Tensor | None = None, token_mask: Tensor | None = None,
    ) -> Tensor:
        """x (B, K, C), mod = ``self.ada(t_emb)`` (B or 1, 9C), kv cross-attention keys/values -> (B, K, C);
        ``query_mask`` (B, K) / ``token_mask`` (B, T) the key masks of the two attentions (None: all keys)."""
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = mod.chunk(9, dim=-1)
        x = x + g1.unsqueeze(1) * self.self_attn(_modulate(self.norm1(x), b1, s1), key_mask=query_mask)
        x = x + g2.unsqueeze(1) * self.cross_attn(_modulate(self.norm2(x), b2, s2), kv, key_mask=token_mask)
        x = x + g3.unsqueeze(1) * self.mlp(_modulate(self.norm3(x), b3, s3))
        return x


class FusedVelocity:
    """``scale * v_theta(., tau_i, z_t)`` at the fixed flow times tau_i of one Euler integration (Eq. 9), for one z_t.

    Everything that depends only on tau and z_t is computed once, before the first step, and folded into
    per-step weights: the adaLN shift and ``1 + scale`` become the affine parameters of each layer norm (one
    kernel instead of norm, multiply and add), the adaLN-Zero gates scale the rows of the output projections,
    ``scale`` (the Euler step) scales the head, and ``in_proj``'s bias is added to z^q_t. A step is then ~25
    tensor calls instead of ~90, the same function up to float32 rounding
    (``tests/model/test_inference_fast_path.py`` compares it with :meth:`VelocityField.forward`). Build it with
    :meth:`VelocityField.fused`.
    """

    def __init__(self, field: VelocityField, cond: Conditioning, kv: KVCache, tau: Tensor, scale: float):
        b, k, c = cond.query_features.shape
        self.b, self.k, self.c, self.horizon = b, k, c, field.horizon
        self.num_heads = field.blocks[0].self_attn.h if len(field.blocks) else 1
        self.eps = field.final_norm.eps
        mod = field.time_modulation(tau)
        self.w_in = field.in_proj.weight.t()
        self.x0 = (cond.query_features + field.in_proj.bias).reshape(b * k, c)
        self.query_mask = None if cond.query_key_mask is None else cond.query_key_mask[:, None, None, :]
        self.token_mask = None if cond.token_key_mask is None else cond.token_key_mask[:, None, None, :]

        def per_step(t: Tensor) -> tuple[Tensor, ...]:
            return t.unbind(0)  # (T, ...) -> T views, sliced once here instead of in every step

        def gated(layer: nn.Linear, gate: Tensor) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
            # gate * (x W^T + b) == x (gate[:, None] * W)^T + gate * b: the gate folded into the projection
            return per_step(layer.weight[None] * gate[:, :, None]), per_step(layer.bias[None] * gate)

        self.blocks = []
        for blk, m, blk_kv in zip(field.blocks, mod.blocks, kv):
            s1, b1, g1, s2, b2, g2, s3, b3, g3 = m.chunk(9, dim=-1)  # (T, C) each
            self.blocks.append({
                "ln": [(per_step(1 + sc), per_step(sh)) for sc, sh in ((s1, b1), (s2, b2), (s3, b3))],
                "qkv": (blk.self_attn.qkv.weight, blk.self_attn.qkv.bias),
                "self_out": gated(blk.self_attn.out, g1),
                "q": (blk.cross_attn.q.weight, blk.cross_attn.q.bias),
                "kv": blk_kv,
                "cross_out": gated(blk.cross_attn.out, g2),
                "fc1": (blk.mlp[0].weight, blk.mlp[0].bias),
                "fc2": gated(blk.mlp[2], g3),
            })
        shift, sc = mod.final.chunk(2, dim=-1)
        self.final_ln = (per_step(1 + sc), per_step(shift))
        self.head = (field.head.weight * scale, field.head.bias * scale)

    def __call__(self, y_tau: Tensor, i: int) -> Tensor:
        """``scale * v_theta(y_tau, tau_i, z_t)``: y_tau (B, K, H, 4) standardized -> (B, K, H, 4)."""
        b, k, c, nh, eps = self.b, self.k, self.c, self.num_heads, self.eps
        x = torch.addmm(self.x0, y_tau.reshape(b * k, -1), self.w_in)  # (B*K, C)
        for p in self.blocks:
            (w1, b1), (w2, b2), (w3, b3) = p["ln"]
            h = F.layer_norm(x, (c,), w1[i], b1[i], eps)
            qkv = F.linear(h, *p["qkv"]).view(b, k, 3, nh, c // nh).permute(2, 0, 3, 1, 4)
            a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=self.query_mask)
            wo, bo = p["self_out"]
            x = x + F.linear(a.transpose(1, 2).reshape(b * k, c), wo[i], bo[i])
            h = F.layer_norm(x, (c,), w2[i], b2[i], eps)
            q = F.linear(h, *p["q"]).view(b, k, nh, c // nh).transpose(1, 2)
            a = F.scaled_dot_product_attention(q, *p["kv"], attn_mask=self.token_mask)
            wo, bo = p["cross_out"]
            x = x + F.linear(a.transpose(1, 2).reshape(b * k, c), wo[i], bo[i])
            h = F.layer_norm(x, (c,), w3[i], b3[i], eps)
            wo, bo = p["fc2"]
            x = x + F.linear(F.gelu(F.linear(h, *p["fc1"]), approximate="tanh"), wo[i], bo[i])
        w, sh = self.final_ln
        out = F.linear(F.layer_norm(x, (c,), w[i], sh[i], eps), *self.head)
        return out.view(b, k, self.horizon, -1)


class VelocityField(nn.Module):
    """v_theta(Y^tau, tau, z_t): standardized noisy horizon (B, K, H, 4) -> velocity (B, K, H, 4) (Eq. 8)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, h = cfg.width, cfg.horizon
        self.horizon = h
        self.in_proj = nn.Linear(4 * h, c)
        self.t_mlp = nn.Sequential(nn.Linear(c, c), nn.SiLU(), nn.Linear(c, c))
        self.blocks = nn.ModuleList(DiTBlock(c, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(c, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(c, 2 * c))
        self.head = nn.Linear(c, 4 * h)
        for m in (self.final_ada[1], self.head):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def key_values(self, cond: Conditioning) -> KVCache:
        """Per-block cross-attention keys/values of z_t, computed once per observation."""
        return [blk.cross_attn.key_values(cond.tokens) for blk in self.blocks]

    def time_modulation(self, tau: Tensor) -> TimeModulation:
        """adaLN-Zero modulations of flow times tau (T,) for every block and the head."""
        t_emb = self.t_mlp(timestep_embedding(tau, self.in_proj.out_features).to(self.in_proj.weight.dtype))
        return TimeModulation([blk.ada(t_emb) for blk in self.blocks], self.final_ada(t_emb))

    def fused(self, cond: Conditioning, kv: KVCache, tau: Tensor, scale: float = 1.0) -> FusedVelocity:
        """``scale * v_theta`` at the flow times ``tau`` (T,) for ``cond`` and its cache ``kv`` (from
        :meth:`key_values`), with every tau- and z_t-only term precomputed: see :class:`FusedVelocity`."""
        return FusedVelocity(self, cond, kv, tau, scale)

    def forward(
        self,
        y_tau: Tensor,
        tau: Tensor | None,
        cond: Conditioning,
        kv: KVCache | None = None,
        mod: TimeModulation | None = None,
    ) -> Tensor:
        """Velocity at flow time tau.

        Args:
            y_tau: (B, K, H, 4) the standardized noisy contact flow Y^tau (Eq. 7).
            tau: (B,) flow-matching time in [0, 1]; may be None when ``mod`` is given.
            cond: z_t from :class:`flowkit.model.encoder.ObservationEncoder`.
            kv: optional cache from :meth:`key_values` (same ``cond``).
            mod: optional precomputed :meth:`time_modulation` of tau (batch B or 1).

        Returns:
            (B, K, H, 4) predicted velocity in standardized flow-contact space.
        """
        b, k, h, ch = y_tau.shape
        if kv is None:
            kv = self.key_values(cond)
        if mod is None:
            if tau is None:
                raise ValueError("VelocityField.forward: give tau or its precomputed time modulation")
            mod = self.time_modulation(tau)
        x = self.in_proj(y_tau.reshape(b, k, h * ch)) + cond.query_features
        for blk, blk_kv, blk_mod in zip(self.blocks, kv, mod.blocks):
            x = blk(x, blk_mod, blk_kv, cond.query_key_mask, cond.token_key_mask)
        shift, scale = mod.final.chunk(2, dim=-1)
        out = self.head(_modulate(self.final_norm(x), shift, scale))
        return out.view(b, k, h, ch)
