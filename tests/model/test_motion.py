"""Motion features P_{t-1} -> P_t in the encoder (ModelConfig.motion_scale_m)."""

import pytest
import torch

from flowkit.errors import ConfigError
from flowkit.model import ModelConfig
from flowkit.model.encoder import cloud_motion
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.pointnet2 import PointNet2Backbone
from flowkit.train.synthetic import tiny_model_config

B, N, K = 2, 64, 8


def _clouds(seed=0):
    g = torch.Generator().manual_seed(seed)
    now = torch.randn(B, N, 3, generator=g) * 0.01
    q = torch.randn(B, K, 3, generator=g) * 0.01
    return now, q


def test_cloud_motion_of_a_small_translation_is_the_translation_at_every_point():
    now, _ = _clouds()
    d = torch.tensor([0.0004, -0.0002, 0.0003])  # well below the point spacing: nearest neighbours are exact
    prev = now - d
    for at_prev in (True, False):
        assert torch.allclose(cloud_motion(prev, now, at_prev=at_prev), d.expand(B, N, 3), atol=1e-7)
    assert torch.count_nonzero(cloud_motion(now, now)) == 0  # a static object has no motion


def test_motion_features_let_pt_and_query_features_see_the_previous_cloud():
    # Without motion features z^q_t and P_t's tokens depend on P_t alone, so the velocity field sees motion
    # only by comparing positions across token sets (on needle_pickup it did not: predictions moved 0.03 mm
    # when P_{t-1} was replaced by P_t). With them, P_t's per-point inputs carry the motion.
    now, q = _clouds()
    prev = now - 0.0005
    for scale, changes in ((0.0, False), (0.001, True)):
        torch.manual_seed(0)
        enc = ContactFlowGenerator(tiny_model_config(cloud_tokens=16, motion_scale_m=scale)).encoder.eval()
        with torch.no_grad():
            moving, static = enc(prev, now, q), enc(now, now, q)
        delta = (moving.query_features - static.query_features).abs().max()
        assert (delta > 1e-3) == changes, (scale, float(delta))


def test_backbone_point_features_must_match_how_it_was_built():
    now, _ = _clouds()
    bb = PointNet2Backbone((16, 4), (0.01, 0.02), (4, 4), (8, 8), 16, point_features=3)
    feats, _ = bb(now, torch.zeros_like(now))
    assert feats.shape == (B, N, 16)
    with pytest.raises(ValueError, match="point_features=3"):
        bb(now)


def test_motion_scale_must_not_be_negative():
    with pytest.raises(ConfigError, match="motion_scale_m"):
        ModelConfig(motion_scale_m=-0.001)
    assert ModelConfig.from_dict({"motion_scale_m": 0.001}).motion_scale_m == 0.001


def test_cpu_real_preset_is_cpu_small_with_motion_features_and_no_magnitude_weight():
    from flowkit.train.config import load_preset

    small, real = load_preset("cpu_small"), load_preset("cpu_real")
    assert real.model == small.model.replace(motion_scale_m=0.001)
    assert real.loss == small.loss.replace(magnitude_cap=1.0)
    assert real.augment == small.augment and real.steps == small.steps


def _sparse_cloud(n_real=13, n=96, seed=1):
    """A needle-like sparse cloud: ``n_real`` points 0.3 mm apart on a 2 cm arc, padded cyclically to n."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, n_real)
    real = torch.stack([0.02 * s, 0.004 * torch.sin(3 * s), 0.0005 * torch.randn(n_real, generator=g)], dim=1)
    return real


def _pad(real, n, order):
    rows = real[order]
    return rows[torch.arange(n) % len(rows)][None], torch.tensor([len(rows)])


def test_aligned_motion_cue_is_zero_on_a_static_sparse_cloud_and_the_shift_on_a_translated_one():
    from flowkit.model.encoder import real_mask

    real, n = _sparse_cloud(), 96
    prev, c_prev = _pad(real, n, torch.arange(13))
    # P_t holds the same real points in another order, so its cyclic padding repeats other rows
    static, c_now = _pad(real, n, torch.randperm(13, generator=torch.Generator().manual_seed(2)))
    rp, rn = real_mask(c_prev, n), real_mask(c_now, n)
    for at_prev in (True, False):
        cue = cloud_motion(prev, static, at_prev=at_prev, real_prev=rp, real_now=rn, align=True)
        assert torch.count_nonzero(cue) == 0
    d = torch.tensor([0.0012, -0.0007, 0.0003])  # 1.4 mm: several times the 0.3 mm point spacing
    moved = static + d
    for at_prev in (True, False):
        cue = cloud_motion(prev, moved, at_prev=at_prev, real_prev=rp, real_now=rn, align=True)
        assert torch.allclose(cue, d.expand(1, n, 3), atol=1e-8)
        # the plain nearest neighbour matches the wrong points at this speed
        plain = cloud_motion(prev, moved, at_prev=at_prev)
        assert (plain - d).norm(dim=-1).max() > 2e-4


def test_aligned_cue_ignores_rows_that_are_not_real_points():
    # A padding row that is not a copy of a real point (e.g. a stale row) must neither be matched nor
    # shift the centroid: with the real masks the cue stays the exact shift.
    from flowkit.model.encoder import real_mask

    real, n = _sparse_cloud(), 32
    prev, c = _pad(real, n, torch.arange(13))
    now = prev + torch.tensor([0.001, 0.0, 0.0])
    now[0, 20:] = 0.05  # junk rows beyond count
    cue = cloud_motion(prev, now, real_prev=real_mask(c, n), real_now=real_mask(c, n), align=True)
    assert torch.allclose(cue, torch.tensor([0.001, 0.0, 0.0]).expand(1, n, 3), atol=1e-8)


def test_motion_cue_must_be_a_known_name():
    with pytest.raises(ConfigError, match="motion_cue"):
        ModelConfig(motion_cue="icp")


def test_aligned_cue_is_not_moved_by_points_leaving_the_cloud():
    # P_t lost 3 of its 13 real points (occluded): its centroid moves by ~1 mm, the object does not.
    # Refined to the median matched offset, the cue is exactly 0 at every point still seen, and a
    # translation across the needle gives exactly the shift there. (Along its axis by about one point
    # spacing a sparse needle is self-similar: no nearest-neighbour cue tells that from a smaller shift.)
    from flowkit.model.encoder import real_mask

    real, n = _sparse_cloud(), 40
    prev, c_prev = _pad(real, n, torch.arange(13))
    now, c_now = _pad(real, n, torch.arange(3, 13))
    assert (real[3:].mean(0) - real.mean(0)).norm() > 5e-4
    kw = {"real_prev": real_mask(c_prev, n), "real_now": real_mask(c_now, n), "align": True}
    cue = cloud_motion(prev, now, at_prev=False, **kw)  # at the points of P_t: all still seen
    assert torch.count_nonzero(cue) == 0
    d = torch.tensor([0.0002, 0.0012, 0.0004])  # the needle lies along x
    cue = cloud_motion(prev, now + d, at_prev=False, **kw)
    assert torch.allclose(cue, d.expand(1, n, 3), atol=1e-8)


def _brute_force_motion(prev, now, real_prev, real_now, shift):
    """NN over the real rows of P_t of (p + shift) - p, every row of P_{t-1}: the definition, one sample."""
    cand = now[real_now]
    d = torch.cdist(prev + shift, cand)
    return cand[d.argmin(dim=1)] - prev


def test_aligned_cue_on_a_batch_with_scattered_real_rows_matches_the_definition():
    # The search runs only up to the batch's last real row; rows after it, and non-real rows in between
    # (patch-mask refills), still get the motion of their own coordinates.
    g = torch.Generator().manual_seed(3)
    b, n = 3, 64
    counts = [10, 25, 17]
    shift = torch.tensor([0.004, -0.002, 0.001])
    prev = torch.zeros(b, n, 3)
    real = torch.zeros(b, n, dtype=torch.bool)
    for i, c in enumerate(counts):
        pts = torch.rand(c, 3, generator=g) * 0.02
        idx = torch.arange(n) % c
        prev[i] = pts[idx]
        real[i, :c] = True
    real[1, 4] = False  # a refill inside the real range: a copy of a kept point
    prev[1, 4] = prev[1, 5]
    now = prev + shift
    got = cloud_motion(prev, now, real_prev=real, real_now=real, align=True)
    for i in range(b):
        want = _brute_force_motion(prev[i], now[i], real[i], real[i], shift)
        assert torch.allclose(got[i], want, atol=1e-7), i
    for i in (0, 2):  # every point has a real copy: a translation gives exactly the shift
        assert torch.allclose(got[i], shift.expand(n, 3), atol=1e-7)


def test_a_cloud_without_real_points_gives_the_same_motion_on_both_search_paths():
    # The CPU KD-tree path and the dense distance matrix (used with autograd or on a GPU) agree, including
    # a sample with no real point at all (NaN shift) beside a normal one.
    g = torch.Generator().manual_seed(5)
    prev = torch.rand(2, 40, 3, generator=g) * 0.02
    now = prev + 0.003
    real = torch.ones(2, 40, dtype=torch.bool)
    real[1] = False
    cpu = cloud_motion(prev, now, real_prev=real, real_now=real, align=True)
    dense = cloud_motion(prev.clone().requires_grad_(), now.clone().requires_grad_(), real_prev=real, real_now=real,
                         align=True).detach()
    assert torch.allclose(cpu[0], dense[0], atol=1e-7)
    assert torch.isnan(cpu[1]).all() == torch.isnan(dense[1]).all()
