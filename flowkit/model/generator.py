"""The contact-flow generator f_theta (Eq. 6): observation encoder g_phi + velocity field v_theta.

Training regresses v_theta on the linear path (Eqs. 7-8, see :mod:`flowkit.train.loss`); inference
integrates Eq. 9 with fixed-step Euler from Gaussian noise, inverts the standardization and clips contact.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from flowkit.model.config import ModelConfig
from flowkit.model.dit import KVCache, VelocityField
from flowkit.model.encoder import Conditioning, ObservationEncoder
from flowkit.model.normalization import Normalization


class ContactFlowGenerator(nn.Module):
    """f_theta: ``(P_{t-1}, P_t, Q_t) -> Y_t`` as a conditional flow-matching model (Eqs. 5-9)."""

    def __init__(self, cfg: ModelConfig, normalization: Normalization | None = None):
        super().__init__()
        self.cfg = cfg
        self.encoder = ObservationEncoder(cfg)
        self.velocity = VelocityField(cfg)
        # Not persistent: normalization.json is the one source of truth, loaded with the weights.
        self.register_buffer("target_mean", torch.zeros(4), persistent=False)
        self.register_buffer("target_std", torch.ones(4), persistent=False)
        self.set_normalization(normalization or Normalization())

    def set_normalization(self, norm: Normalization) -> None:
        """Use ``norm`` to standardize targets (training) and to invert predictions (inference)."""
        self.normalization = norm
        self.target_mean.copy_(torch.tensor(norm.mean, dtype=torch.float32))
        self.target_std.copy_(torch.tensor(norm.std, dtype=torch.float32))

    def standardize(self, target: Tensor) -> Tensor:
        """(..., 4) physical contact flow -> standardized (the tilde-Y of Eq. 7)."""
        return (target - self.target_mean) / self.target_std

    def unstandardize(self, y: Tensor) -> Tensor:
        """(..., 4) standardized -> physical units (displacement m, contact)."""
        return y * self.target_std + self.target_mean

    def encode(self, cloud_prev: Tensor, cloud_now: Tensor, queries: Tensor, **inputs: Tensor | None) -> Conditioning:
        """z_t = g_phi(P_{t-1}, P_t, Q_t) (Eq. 5); shapes (B, N, 3), (B, N, 3), (B, K, 3).

        ``inputs``: the optional per-sample inputs of :meth:`ObservationEncoder.forward` (``real_prev``,
        ``real_now``, ``query_visible``, ``query_known``); a missing one means all points real, all
        queries visible and known."""
        return self.encoder(cloud_prev, cloud_now, queries, **inputs)

    def forward(
        self, cloud_prev: Tensor, cloud_now: Tensor, queries: Tensor, y_tau: Tensor, tau: Tensor,
        **inputs: Tensor | None,
    ) -> Tensor:
        """Training forward: v_theta(Y^tau, tau, z_t) (Eq. 8).

        Args:
            cloud_prev, cloud_now: (B, N, 3) metres, object frame.
            queries: (B, K, 3) metres, object frame.
            y_tau: (B, K, H, 4) standardized noisy targets; tau: (B,) in [0, 1].
            inputs: optional ``real_prev``, ``real_now``, ``query_visible``, ``query_known``, see :meth:`encode`.

        Returns:
            (B, K, H, 4) velocity in standardized space.
        """
        return self.velocity(y_tau, tau, self.encode(cloud_prev, cloud_now, queries, **inputs))

    def sample(
        self,
        cloud_prev: Tensor,
        cloud_now: Tensor,
        queries: Tensor,
        *,
        steps: int | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        **inputs: Tensor | None,
    ) -> tuple[Tensor, Tensor]:
        """Generate contact flow by fixed-step Euler integration of Eq. 9 from tau = 0 to 1.

        Args:
            cloud_prev, cloud_now: (B, N, 3); queries: (B, K, 3); metres, object frame.
            inputs: optional ``real_prev``, ``real_now``, ``query_visible``, ``query_known``, see :meth:`encode`.
            steps: Euler steps (default ``cfg.euler_steps``).
            noise: (B, K, H, 4) the starting sample Y^0; drawn from N(0, I) with ``generator`` if None.

        Returns:
            flow (B, K, H, 3) displacements q_{t+h} - q_t in metres (object frame) and contact (B, K, H)
            clipped to [0, 1].
        """
        b, k = queries.shape[:2]
        cond = self.encode(cloud_prev, cloud_now, queries, **inputs)  # z_t computed once
        if noise is None:
            noise = torch.randn(
                (b, k, self.cfg.horizon, 4), generator=generator, device=queries.device, dtype=queries.dtype
            )
        return self.integrate(cond, noise, steps=steps)

    def integrate(
        self, cond: Conditioning, noise: Tensor, *, steps: int | None = None, kv: KVCache | None = None
    ) -> tuple[Tensor, Tensor]:
        """Fixed-step Euler integration of Eq. 9 from ``noise`` given an already computed z_t.

        Several samples of one observation reuse ``cond`` and the cross-attention cache ``kv``
        (from ``self.velocity.key_values(cond)``; computed here when None).

        Args:
            cond: z_t from :meth:`encode` for (B, K) queries.
            noise: (B, K, H, 4) the starting sample Y^0 in standardized space.
            steps: Euler steps (default ``cfg.euler_steps``).

        Returns:
            flow (B, K, H, 3) metres (object frame) and contact (B, K, H) clipped to [0, 1].
        """
        steps = steps or self.cfg.euler_steps
        if kv is None:
            kv = self.velocity.key_values(cond)
        y = noise
        dt = 1.0 / steps
        # Everything that depends on tau and z_t alone (adaLN modulations and gates, the cross-attention
        # keys/values, z^q_t) is folded in once for all steps; each step evaluates dt * v_theta.
        taus = torch.tensor([i * dt for i in range(steps)], device=y.device, dtype=y.dtype)
        dt_velocity = self.velocity.fused(cond, kv, taus, scale=dt)
        for i in range(steps):
            y = y + dt_velocity(y, i)
        out = self.unstandardize(y)
        return out[..., :3], out[..., 3].clamp(0.0, 1.0)
