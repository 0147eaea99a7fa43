"""Predictor facade over a trained contact-flow generator (SAM2/CoTracker-style).

>>> pred = Predictor.from_checkpoint("runs/cpu_small")
>>> flow, contact = pred.predict(cloud_prev, cloud_now, queries)   # (K, H, 3) m, (K, H)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from flowkit.errors import InputError
from flowkit.model.checkpoint import load_generator
from flowkit.model.generator import ContactFlowGenerator


def _as_tensor(x: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if not t.is_floating_point():
        t = t.float()
    if t.ndim not in (2, 3) or t.shape[-1] != 3:
        raise InputError(f"predict: {name} must be (N, 3) or (B, N, 3) metres in the object frame, got {tuple(t.shape)}")
    if t.shape[-2] == 0:
        raise InputError(f"predict: {name} is empty ({tuple(t.shape)}); give at least one point")
    if not torch.isfinite(t).all():
        raise InputError(f"predict: {name} contains NaN or inf; drop invalid points before predicting")
    return t.float()


class Predictor:
    """Generates contact flow for query points from two consecutive object clouds (Eqs. 5, 9)."""

    def __init__(self, model: ContactFlowGenerator, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", *, use_ema: bool = True) -> Predictor:
        """Load a run folder (``runs/NAME``, newest checkpoint) or a step folder; EMA weights by default."""
        return cls(load_generator(path, use_ema=use_ema, device=device), device)

    @property
    def horizon(self) -> int:
        """H, the future steps predicted per query."""
        return self.model.cfg.horizon

    @torch.inference_mode()
    def predict(
        self,
        cloud_prev: np.ndarray | torch.Tensor,
        cloud_now: np.ndarray | torch.Tensor,
        queries: np.ndarray | torch.Tensor,
        *,
        steps: int | None = None,
        seed: int | None = None,
        noise: np.ndarray | torch.Tensor | None = None,
        noise_scale: float = 1.0,
        count_prev: int | np.ndarray | None = None,
        count_now: int | np.ndarray | None = None,
        query_visible: np.ndarray | None = None,
        query_known: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Contact flow for ``queries`` (Eq. 9: z_t once, fixed-step Euler, standardization inverted).

        Args:
            cloud_prev: (N, 3) or (B, N, 3) P_{t-1}, metres, object frame.
            cloud_now: (N, 3) or (B, N, 3) P_t, same shape as ``cloud_prev``.
            queries: (K, 3) or (B, K, 3) Q_t, metres, object frame; (K, 3) is shared across a batch.
            steps: Euler steps (default: the checkpoint's ``euler_steps``).
            seed: seeds the starting noise for reproducible samples (default: torch's global RNG).
            noise: (B?, K, H, 4) explicit starting noise, overrides ``seed``.
            noise_scale: multiplies the drawn starting noise (``seed`` or torch's global RNG; not an explicit
                ``noise``): the sampling temperature. 1 samples the learned distribution (Eq. 9 from N(0, I)); 0
                integrates from the prior's mean, one deterministic prediction per input (the flow's image of
                the noise's centre, a mode-seeking answer rather than a sample).
            count_prev, count_now: real points of each cloud, () or (B,) (rows beyond repeat them, as
                ``observation.pointcloud_count``); None: every row is real.
            query_visible, query_known: (K,) or (B, K) in {0, 1} (``observation.query_visibility`` /
                ``query_known``); None: every query visible / known.

        Returns:
            flow (B?, K, H, 3) float32 displacements q_{t+h} - q_t in metres, object frame, and contact
            (B?, K, H) float32 in [0, 1]; the batch axis only when an input had one.
        """
        prev, now, q = (_as_tensor(x, n) for x, n in ((cloud_prev, "cloud_prev"), (cloud_now, "cloud_now"), (queries, "queries")))
        if prev.shape != now.shape:
            raise InputError(f"predict: cloud_prev {tuple(prev.shape)} and cloud_now {tuple(now.shape)} must have the same shape")
        batched = prev.ndim == 3 or q.ndim == 3
        if prev.ndim == 2:
            prev, now = prev[None], now[None]
        if q.ndim == 2:
            q = q[None].expand(prev.shape[0], -1, -1)
        if prev.shape[0] != q.shape[0]:
            if prev.shape[0] == 1:
                prev, now = prev.expand(q.shape[0], -1, -1), now.expand(q.shape[0], -1, -1)
            else:
                raise InputError(f"predict: clouds have batch {prev.shape[0]} but queries have batch {q.shape[0]}")
        b, k = q.shape[:2]
        shape = (b, k, self.horizon, 4)
        start: torch.Tensor | None = None
        if noise is not None:
            start = torch.as_tensor(np.asarray(noise) if not isinstance(noise, torch.Tensor) else noise).float()
            if start.ndim == 3:
                start = start[None]
            if tuple(start.shape) != shape:
                raise InputError(f"predict: noise must be {shape} (B, K, H, 4), got {tuple(start.shape)}")
        elif seed is not None:
            g = torch.Generator(device="cpu").manual_seed(int(seed))
            start = torch.randn(shape, generator=g)
        if not (np.isfinite(noise_scale) and noise_scale >= 0.0):
            raise InputError(f"predict: noise_scale must be a finite number >= 0, got {noise_scale!r}")
        if noise is None and noise_scale != 1.0:
            start = (torch.randn(shape) if start is None else start) * float(noise_scale)
        dev = self.device
        n = prev.shape[1]
        inputs: dict[str, torch.Tensor] = {}
        for name, count in (("real_prev", count_prev), ("real_now", count_now)):
            if count is not None:
                c = torch.as_tensor(np.asarray(count, dtype=np.int64).reshape(-1)).expand(b)
                inputs[name] = (torch.arange(n)[None, :] < c[:, None]).to(dev)
        for name, flag in (("query_visible", query_visible), ("query_known", query_known)):
            if flag is not None:
                f = torch.as_tensor(np.asarray(flag, dtype=np.float32))
                inputs[name] = (f[None] if f.ndim == 1 else f).expand(b, k).to(dev)
        flow, contact = self.model.sample(
            prev.to(dev), now.to(dev), q.to(dev), steps=steps, noise=None if start is None else start.to(dev),
            **inputs,
        )
        flow_np, contact_np = flow.float().cpu().numpy(), contact.float().cpu().numpy()
        if not batched:
            return flow_np[0], contact_np[0]
        return flow_np, contact_np
