"""DP3, the 3D Diffusion Policy of Ze et al. 2024, as a baseline: point cloud + proprioception -> an action chunk.

The model has three parts, each as in the paper at a size that trains on CPU:

- :class:`PointCloudEncoder`: DP3's compact encoder, a per-point MLP ``3 -> 64 -> 128 -> 256`` (Linear, LayerNorm,
  ReLU), a max-pool over the real points (rows beyond ``count`` are padding and never win the max), and a
  projection to a ``feature_dim`` (64) feature with LayerNorm; its input is ``num_points`` rows of P_t by farthest
  point sampling (:func:`downsample_cloud`).
- :class:`FiLMDenoiser`: an MLP over the flattened action chunk (H_a, D), its residual blocks FiLM-conditioned on
  the diffusion step embedding, the cloud feature and the normalised state (DP3 uses a 1D temporal conv UNet; the
  MLP is its small CPU stand-in, the conditioning the same).
- :class:`DiffusionSchedule`: DDPM training with epsilon prediction (squared-cosine betas, Diffusion Policy's
  ``squaredcos_cap_v2``) and deterministic DDIM sampling (eta = 0) over ``inference_steps`` steps. torch has no
  diffusion scheduler and ``diffusers`` is not a dependency, so it is written here (Song et al. 2021, Eq. 12).

State and action are min-max normalised to [-1, 1] per dimension (:class:`MinMaxNormalizer`, Diffusion Policy's
convention); the cloud is divided by ``cloud_scale_m``. Shapes: B batch, N cloud rows, S state size (8 per arm),
H_a the chunk length.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from flowkit.model.config import Config, _check


@dataclass(frozen=True, kw_only=True)
class DP3Config(Config):
    """The DP3 model's sizes and diffusion settings."""

    horizon: int = 16
    """H_a, actions per predicted chunk (one per recorded frame)."""
    n_act: int = 4
    """Actions of a chunk executed before replanning (the first ``n_act``)."""
    encoder_dims: tuple[int, ...] = (64, 128, 256)
    """Widths of the per-point MLP (DP3: 64, 128, 256)."""
    feature_dim: int = 64
    """Size of the projected cloud feature (DP3: 64)."""
    num_points: int = 256
    """M cloud rows fed to the encoder: farthest point sampling of P_t's real rows (:func:`downsample_cloud`, DP3's
    downsampling), the same rule in training and at deploy."""
    cloud_scale_m: float = 0.05
    """Cloud coordinates (metres, object frame) are divided by this before the encoder."""
    hidden: int = 256
    """Width of the denoiser's residual blocks."""
    depth: int = 3
    """Residual blocks of the denoiser."""
    step_embed_dim: int = 64
    """Size of the sinusoidal diffusion-step embedding."""
    train_timesteps: int = 100
    """T of the DDPM forward process (Diffusion Policy: 100)."""
    inference_steps: int = 10
    """DDIM steps at inference (DP3: 10)."""
    clip_sample: bool = True
    """Clip the predicted clean chunk to [-1, 1] at every DDIM step (the normalised range)."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.horizon >= 1, c, "horizon", self.horizon, "use >= 1")
        _check(1 <= self.n_act <= self.horizon, c, "n_act", self.n_act, f"use 1..horizon ({self.horizon})")
        _check(len(self.encoder_dims) >= 1 and all(d >= 1 for d in self.encoder_dims), c, "encoder_dims",
               self.encoder_dims, "give positive widths, e.g. [64, 128, 256]")
        _check(self.feature_dim >= 1, c, "feature_dim", self.feature_dim, "use >= 1")
        _check(self.num_points >= 1, c, "num_points", self.num_points, "use >= 1")
        _check(self.cloud_scale_m > 0, c, "cloud_scale_m", self.cloud_scale_m, "use metres > 0")
        _check(self.hidden >= 1 and self.depth >= 1, c, "hidden/depth", (self.hidden, self.depth), "use >= 1")
        _check(self.step_embed_dim >= 2 and self.step_embed_dim % 2 == 0, c, "step_embed_dim",
               self.step_embed_dim, "use an even number >= 2")
        _check(self.train_timesteps >= 2, c, "train_timesteps", self.train_timesteps, "use >= 2")
        _check(1 <= self.inference_steps <= self.train_timesteps, c, "inference_steps", self.inference_steps,
               f"use 1..train_timesteps ({self.train_timesteps})")


def downsample_cloud(cloud_m: np.ndarray, count: int, m: int) -> tuple[np.ndarray, int]:
    """(M, 3) float32 rows and their real count from a cloud's ``count`` real rows (N, 3), metres: farthest point
    sampling from row 0 when there are more than ``m``, else every real row followed by copies of the last (padding,
    masked by the count)."""
    from flowkit.geometry.fps import farthest_point_rows

    real = np.asarray(cloud_m, dtype=np.float32)[: max(1, int(count))]
    if len(real) > m:
        return farthest_point_rows(real, m, start_index=0).astype(np.float32), m
    pad = np.repeat(real[-1:], m - len(real), axis=0)
    return np.concatenate([real, pad]).astype(np.float32), len(real)


class PointCloudEncoder(nn.Module):
    """DP3's encoder: per-point MLP (Linear, LayerNorm, ReLU), max-pool over real rows, projection + LayerNorm."""

    def __init__(self, dims: tuple[int, ...] = (64, 128, 256), feature_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        d_in = 3
        for d in dims:
            layers += [nn.Linear(d_in, d), nn.LayerNorm(d), nn.ReLU()]
            d_in = d
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(d_in, feature_dim), nn.LayerNorm(feature_dim))

    def forward(self, cloud: torch.Tensor, count: torch.Tensor | None = None) -> torch.Tensor:
        """cloud: (B, N, 3); count: (B,) real rows (rows >= count are padding; None: all real) -> (B, feature_dim).

        A cloud with no real row pools over all rows rather than over nothing."""
        h = self.mlp(cloud)  # (B, N, C)
        if count is not None:
            n = cloud.shape[1]
            real = torch.arange(n, device=cloud.device)[None, :] < count.reshape(-1, 1).clamp(min=1)
            h = h.masked_fill(~real[..., None], float("-inf"))
        return self.proj(h.max(dim=1).values)


def step_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) integer diffusion steps -> (B, dim) sinusoidal embedding (Transformer / DDPM style)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.sin(), a.cos()], dim=-1)


class _FiLMBlock(nn.Module):
    def __init__(self, width: int, cond_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.lin1 = nn.Linear(width, width)
        self.film = nn.Linear(cond_dim, 2 * width)
        self.lin2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).chunk(2, dim=-1)
        h = torch.relu(self.lin1(self.norm(x)))
        h = h * (1 + scale) + shift  # FiLM (Perez et al. 2018), as Diffusion Policy's conditional blocks
        return x + self.lin2(torch.relu(h))


class FiLMDenoiser(nn.Module):
    """eps_theta(x_k, k, cond): an MLP over the flattened (H_a, D) chunk with FiLM-conditioned residual blocks."""

    def __init__(self, horizon: int, action_dim: int, cond_dim: int, *, hidden: int = 256, depth: int = 3,
                 step_embed_dim: int = 64):
        super().__init__()
        self.horizon, self.action_dim, self.step_embed_dim = horizon, action_dim, step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(step_embed_dim, step_embed_dim), nn.Mish(),
                                      nn.Linear(step_embed_dim, step_embed_dim))
        c = cond_dim + step_embed_dim
        self.inp = nn.Linear(horizon * action_dim, hidden)
        self.blocks = nn.ModuleList([_FiLMBlock(hidden, c) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, horizon * action_dim))

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x: (B, H_a, D) noisy chunk; k: (B,) diffusion steps; cond: (B, C) -> (B, H_a, D) predicted noise."""
        b = x.shape[0]
        c = torch.cat([cond, self.step_mlp(step_embedding(k, self.step_embed_dim))], dim=-1)
        h = self.inp(x.reshape(b, -1))
        for blk in self.blocks:
            h = blk(h, c)
        return self.out(h).reshape(b, self.horizon, self.action_dim)


class DiffusionSchedule(nn.Module):
    """DDPM forward process (squared-cosine betas) with epsilon prediction, and DDIM (eta = 0) sampling."""

    def __init__(self, train_timesteps: int = 100, *, clip_sample: bool = True):
        super().__init__()
        T = int(train_timesteps)
        # Nichol & Dhariwal 2021 cosine schedule, betas capped at 0.999 (diffusers' squaredcos_cap_v2)
        f = (lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2)
        betas = torch.tensor([min(1 - f((i + 1) / T) / f(i / T), 0.999) for i in range(T)], dtype=torch.float64)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, dim=0).float(), persistent=False)
        self.train_timesteps = T
        self.clip_sample = clip_sample

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """q(x_k | x_0) = sqrt(abar_k) x_0 + sqrt(1 - abar_k) eps; x0, noise: (B, ...); k: (B,) steps."""
        a = self.alphas_cumprod[k].reshape(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def ddim_timesteps(self, steps: int) -> list[int]:
        """The ``steps`` DDIM steps, descending (evenly spaced, diffusers' 'leading' spacing)."""
        stride = self.train_timesteps // steps
        return [i * stride for i in range(steps)][::-1]

    def sample(self, eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x_T: torch.Tensor,
               steps: int) -> torch.Tensor:
        """Deterministic DDIM from the noise ``x_T`` (B, ...); ``eps_fn(x_k, k (B,)) -> eps``; returns x_0.

        Each step predicts x_0 = (x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k) and moves to the previous step's
        marginal with the same eps; the last step goes to abar = 1 (the clean chunk)."""
        x = x_T
        ts = self.ddim_timesteps(steps)
        for i, k in enumerate(ts):
            kk = torch.full((x.shape[0],), k, dtype=torch.long, device=x.device)
            eps = eps_fn(x, kk)
            a = self.alphas_cumprod[k]
            a_prev = self.alphas_cumprod[ts[i + 1]] if i + 1 < len(ts) else torch.ones((), device=x.device)
            x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
            if self.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - a.sqrt() * x0) / (1 - a).sqrt()  # the noise consistent with the clipped x_0
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x


class MinMaxNormalizer(nn.Module):
    """Per-dimension min-max map of (..., D) values to [-1, 1]; a constant dimension maps to 0."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).clone())

    def _span(self) -> torch.Tensor:
        return (self.high - self.low).clamp(min=1e-6)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Raw values -> [-1, 1]; a dimension constant in the training data maps to 0 whatever its live value (an
        idle arm's pose: scaling its micrometre jitter by the 1e-6 floor fed the policy values of ~1e3)."""
        y = 2 * (x - self.low) / self._span() - 1
        return torch.where(self.high - self.low > 1e-6, y, torch.zeros_like(y))

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """[-1, 1] -> raw values."""
        return (y + 1) / 2 * self._span() + self.low


class DP3(nn.Module):
    """The whole policy: cloud feature + normalised state condition the denoiser of a normalised action chunk."""

    def __init__(self, cfg: DP3Config, state_dim: int, action_dim: int, *, state_low, state_high, action_low,
                 action_high):
        super().__init__()
        self.cfg, self.state_dim, self.action_dim = cfg, int(state_dim), int(action_dim)
        self.encoder = PointCloudEncoder(tuple(cfg.encoder_dims), cfg.feature_dim)
        self.denoiser = FiLMDenoiser(cfg.horizon, self.action_dim, cfg.feature_dim + self.state_dim,
                                     hidden=cfg.hidden, depth=cfg.depth, step_embed_dim=cfg.step_embed_dim)
        self.schedule = DiffusionSchedule(cfg.train_timesteps, clip_sample=cfg.clip_sample)
        self.state_norm = MinMaxNormalizer(state_low, state_high)
        self.action_norm = MinMaxNormalizer(action_low, action_high)

    def condition(self, cloud: torch.Tensor, count: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) cloud (m, object frame), (B,) count, (B, S) raw state -> (B, feature_dim + S)."""
        return torch.cat([self.encoder(cloud / self.cfg.cloud_scale_m, count), self.state_norm.normalize(state)], -1)

    def loss(self, cloud: torch.Tensor, count: torch.Tensor | None, state: torch.Tensor, actions: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM epsilon-prediction MSE on a batch; actions: (B, H_a, D) raw (metres, quaternion, radians)."""
        x0 = self.action_norm.normalize(actions)
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        k = torch.randint(0, self.schedule.train_timesteps, (x0.shape[0],), generator=generator, device=x0.device)
        eps = self.denoiser(self.schedule.add_noise(x0, noise, k), k, self.condition(cloud, count, state))
        return torch.mean((eps - noise) ** 2)

    @torch.inference_mode()
    def sample(self, cloud: torch.Tensor, count: torch.Tensor | None, state: torch.Tensor, *,
               generator: torch.Generator | None = None, steps: int | None = None) -> torch.Tensor:
        """(B, H_a, D) raw action chunk by DDIM from seeded noise."""
        cond = self.condition(cloud, count, state)
        x_T = torch.randn((cond.shape[0], self.cfg.horizon, self.action_dim), generator=generator)
        x0 = self.schedule.sample(lambda x, k: self.denoiser(x, k, cond), x_T, steps or self.cfg.inference_steps)
        return self.action_norm.unnormalize(x0)
