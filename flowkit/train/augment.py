"""Training augmentation (Sec. "Supervision weighting and augmentation"), batched and seeded.

Rotation is applied consistently to both clouds, the queries and the displacement targets (contact is
rotation invariant); Point-MAE-style masking removes local patches of the clouds to simulate partial
observations, keeping N fixed by re-using kept points. All randomness comes from an explicit
``torch.Generator`` so a training step is reproducible from (seed, step) alone.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from flowkit.train.data import Batch


def random_rotations(b: int, mode: str, *, max_angle_deg: float = 180.0, generator: torch.Generator | None = None) -> Tensor:
    """(B, 3, 3) rotation matrices: about z (``"z"``, angle uniform in +-max_angle_deg), uniform SO(3)
    (``"so3"``, from normalized Gaussian quaternions) or identities (``"none"``)."""
    if mode == "none":
        return torch.eye(3).expand(b, 3, 3).clone()
    if mode == "z":
        a = (torch.rand(b, generator=generator) * 2 - 1) * math.radians(max_angle_deg)
        c, s = torch.cos(a), torch.sin(a)
        z, o = torch.zeros_like(a), torch.ones_like(a)
        return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).view(b, 3, 3)
    if mode == "so3":
        q = torch.randn(b, 4, generator=generator)
        w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
        return torch.stack(
            [
                1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
            ],
            dim=-1,
        ).view(b, 3, 3)
    raise ValueError(f"unknown rotation mode {mode!r}; use none, z or so3")


def rotate_batch(batch: Batch, R: Tensor) -> Batch:
    """Rotate clouds, queries and displacement targets by R (B, 3, 3) about the object-frame origin.

    Points p become R p; displacements d = q_{t+h} - q_t become R d, so rotated queries + rotated
    displacements equal the rotated moved points. Contact, masks and visibility are unchanged.
    """
    Rt = R.transpose(1, 2).to(batch.cloud_now.dtype)
    target = batch.target.clone()
    b, k, h, _ = target.shape
    target[..., :3] = (target[..., :3].reshape(b, k * h, 3) @ Rt).view(b, k, h, 3)
    return batch.replace(
        cloud_prev=batch.cloud_prev @ Rt, cloud_now=batch.cloud_now @ Rt, queries=batch.queries @ Rt, target=target
    )


def mask_patches(
    cloud_prev: Tensor,
    cloud_now: Tensor,
    *,
    num_patches: int,
    mask_ratio: float,
    prob: float = 1.0,
    generator: torch.Generator | None = None,
    return_keep: bool = False,
) -> tuple[Tensor, ...]:
    """Point-MAE-style patch masking of both clouds with shared patch centres.

    Centres are ``num_patches`` random points of P_t; every point of either cloud belongs to its nearest
    centre's patch; ``round(mask_ratio * num_patches)`` patches are removed from both clouds (the same
    region, as a tool occluding it would), and removed points are replaced by random kept points so the
    clouds stay (B, N, 3). Samples are masked with probability ``prob``.

    Args:
        cloud_prev, cloud_now: (B, N, 3).

    Returns:
        The masked (cloud_prev, cloud_now), same shapes; with ``return_keep`` also (keep_prev, keep_now),
        (B, N) bool, False for the rows that were replaced (copies of kept rows, not real points).
    """
    b, n, _ = cloud_now.shape
    p = min(num_patches, n)
    n_mask = int(round(mask_ratio * p))
    if n_mask == 0 or prob <= 0:
        if return_keep:
            all_kept = torch.ones(b, n, dtype=torch.bool, device=cloud_now.device)
            return cloud_prev, cloud_now, all_kept, all_kept
        return cloud_prev, cloud_now
    centre_idx = torch.rand(b, n, generator=generator).argsort(dim=1)[:, :p]  # (B, P) distinct points
    centres = torch.gather(cloud_now, 1, centre_idx[..., None].expand(-1, -1, 3))
    masked_patch = torch.zeros(b, p, dtype=torch.bool)
    masked_patch.scatter_(1, torch.rand(b, p, generator=generator).argsort(dim=1)[:, :n_mask], True)
    apply = torch.rand(b, generator=generator) < prob
    out, kept = [], []
    for cloud in (cloud_prev, cloud_now):
        owner = torch.cdist(cloud, centres).argmin(dim=-1)  # (B, N)
        drop = torch.gather(masked_patch, 1, owner) & apply[:, None]
        keep = ~drop
        ok = keep.any(dim=1)  # a cloud with nothing kept stays whole
        keep = torch.where(ok[:, None], keep, torch.ones_like(keep))
        fill = torch.multinomial(keep.float(), n, replacement=True, generator=generator)  # (B, N) kept rows
        src = torch.where(keep, torch.arange(n).expand(b, n), fill)
        out.append(torch.gather(cloud, 1, src[..., None].expand(-1, -1, 3)))
        kept.append(keep)
    if return_keep:
        return out[0], out[1], kept[0], kept[1]
    return out[0], out[1]
