"""Rotation augmentation keeps targets consistent; patch masking removes local regions deterministically."""

import torch

from flowkit.train.augment import mask_patches, random_rotations, rotate_batch
from flowkit.train.data import Batch


def _batch(b=3, n=64, k=8, h=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g) * 0.02
    return Batch(cloud_prev=r(b, n, 3), cloud_now=r(b, n, 3), queries=r(b, k, 3), visibility=torch.ones(b, k),
                 target=torch.cat([r(b, k, h, 3), torch.rand(b, k, h, 1, generator=g)], -1),
                 valid=torch.ones(b, k, h), sample_valid=torch.ones(b))


def test_rotating_queries_and_targets_equals_rotating_the_moved_points():
    batch = _batch()
    for mode in ("z", "so3"):
        R = random_rotations(3, mode, generator=torch.Generator().manual_seed(1))
        rot = rotate_batch(batch, R)
        moved = batch.queries[:, :, None] + batch.target[..., :3]  # q_{t+h}
        moved_rot = torch.einsum("bij,bkhj->bkhi", R, moved)
        assert torch.allclose(rot.queries[:, :, None] + rot.target[..., :3], moved_rot, atol=1e-7)
        assert torch.allclose(rot.cloud_now, torch.einsum("bij,bnj->bni", R, batch.cloud_now), atol=1e-7)
        assert torch.allclose(rot.cloud_prev, torch.einsum("bij,bnj->bni", R, batch.cloud_prev), atol=1e-7)
        assert torch.equal(rot.target[..., 3], batch.target[..., 3])  # contact untouched
        assert not torch.allclose(rot.queries, batch.queries)


def test_rotations_are_proper_and_z_mode_keeps_z():
    for mode in ("z", "so3"):
        R = random_rotations(16, mode, generator=torch.Generator().manual_seed(0))
        assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(16, 3, 3), atol=1e-6)
        assert torch.allclose(torch.linalg.det(R), torch.ones(16), atol=1e-6)
    Rz = random_rotations(16, "z", generator=torch.Generator().manual_seed(0))
    assert torch.allclose(Rz[:, 2], torch.tensor([0.0, 0.0, 1.0]).expand(16, 3))
    small = random_rotations(100, "z", max_angle_deg=10.0, generator=torch.Generator().manual_seed(0))
    assert (small[:, 0, 0] >= torch.cos(torch.deg2rad(torch.tensor(10.0))) - 1e-6).all()
    assert torch.equal(random_rotations(2, "none"), torch.eye(3).expand(2, 3, 3))


def test_patch_masking_removes_regions_keeps_shape_and_is_seeded():
    batch = _batch(b=2, n=128)
    g = lambda: torch.Generator().manual_seed(7)
    prev, now = mask_patches(batch.cloud_prev, batch.cloud_now, num_patches=16, mask_ratio=0.5, generator=g())
    prev2, now2 = mask_patches(batch.cloud_prev, batch.cloud_now, num_patches=16, mask_ratio=0.5, generator=g())
    assert now.shape == batch.cloud_now.shape and prev.shape == batch.cloud_prev.shape
    assert torch.equal(now, now2) and torch.equal(prev, prev2)
    for b in range(2):
        orig = batch.cloud_now[b]
        # every output point is an original point, and a good part of the originals are gone
        same = (now[b][:, None] == orig[None]).all(-1)  # (N_out, N_orig) exact matches
        assert same.any(dim=1).all()
        present = same.any(dim=0)
        assert 0.2 < (~present).float().mean() < 0.8


def test_patch_masking_with_prob_zero_or_ratio_zero_is_identity():
    batch = _batch()
    for kw in ({"mask_ratio": 0.0, "prob": 1.0}, {"mask_ratio": 0.5, "prob": 0.0}):
        prev, now = mask_patches(batch.cloud_prev, batch.cloud_now, num_patches=8, **kw,
                                 generator=torch.Generator().manual_seed(0))
        assert torch.equal(now, batch.cloud_now) and torch.equal(prev, batch.cloud_prev)
