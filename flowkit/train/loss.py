"""The weighted flow-matching objective (Eqs. 7-8), as pure functions of tensors.

``loss_weights`` builds W (B, K, H, 4): flow channels get ``valid * occlusion factor * magnitude weight``,
the contact channel gets ``valid * contact_weight``; ``weighted_mse`` is ||v - u||^2_W normalized by the
total weight.
"""

from __future__ import annotations

import torch
from torch import Tensor


def loss_weights(
    target: Tensor,
    valid: Tensor,
    visibility: Tensor,
    *,
    occluded_flow_weight: float,
    magnitude_scale_m: float,
    magnitude_cap: float,
    contact_weight: float = 1.0,
    sample_valid: Tensor | None = None,
    contact_valid: Tensor | None = None,
) -> Tensor:
    """Per-element weights W of Eq. 8 (Sec. "Supervision weighting and augmentation").

    Args:
        target: (B, K, H, 4) ground-truth contact flow in physical units (displacement m, contact).
        valid: (B, K, H) contact_flow_valid; 0 excludes invalid queries, lost tracks, missing labels.
        visibility: (B, K) query_visibility at t; occluded queries (0) get ``occluded_flow_weight`` on the
            three flow channels and keep their contact weight.
        magnitude_scale_m, magnitude_cap: flow weight ``min(1 + |dy| / magnitude_scale_m, magnitude_cap)``
            with |dy| the true displacement norm in metres.
        sample_valid: (B,) optional, 0 drops a whole sample (e.g. an empty cloud).
        contact_valid: (B, K, H) optional contact_flow_contact_valid: where the contact channel is
            supervised (it is kept while a query is hidden, Eq. 4); None: ``valid``.

    Returns:
        (B, K, H, 4) non-negative weights.
    """
    valid = valid.to(target.dtype)
    c_valid = valid if contact_valid is None else contact_valid.to(target.dtype)
    if sample_valid is not None:
        valid = valid * sample_valid.to(target.dtype)[:, None, None]
        c_valid = c_valid * sample_valid.to(target.dtype)[:, None, None]
    vis = visibility.to(target.dtype)
    occl = vis + (1.0 - vis) * occluded_flow_weight  # (B, K)
    mag = torch.clamp(1.0 + target[..., :3].norm(dim=-1) / magnitude_scale_m, max=magnitude_cap)
    w_flow = valid * occl[:, :, None] * mag  # (B, K, H)
    w_contact = c_valid * contact_weight
    return torch.cat([w_flow[..., None].expand(*w_flow.shape, 3), w_contact[..., None]], dim=-1)


def weighted_mse(pred: Tensor, target: Tensor, weights: Tensor, eps: float = 1e-8) -> Tensor:
    """||pred - target||^2_W: sum(W * (pred - target)^2) / sum(W), summed over batch, queries, steps, channels."""
    return (weights * (pred - target).square()).sum() / weights.sum().clamp_min(eps)


def flow_matching_path(y: Tensor, noise: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
    """Eq. 7: Y^tau = (1 - tau) eps + tau Y and the constant target velocity Y - eps.

    Args:
        y: (B, K, H, 4) standardized targets; noise: same shape, N(0, I); tau: (B,) in [0, 1].

    Returns:
        (Y^tau, Y - eps), both (B, K, H, 4).
    """
    t = tau.view(-1, *([1] * (y.ndim - 1))).to(y.dtype)
    return (1.0 - t) * noise + t * y, y - noise
