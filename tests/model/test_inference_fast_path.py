"""The CPU inference fast paths compute what the straightforward code computes.

Three paths of one prediction: the fused Euler velocity (:class:`flowkit.model.dit.FusedVelocity`, tau- and
z_t-only terms folded in once), farthest point sampling in numpy, and the aligned motion cue's shift search
in numpy. Each is compared with the reference computation on random weights and inputs: the indices and
motion offsets bitwise, the prediction to float32 rounding.
"""

import numpy as np
import pytest
import torch

from flowkit.model import ContactFlowGenerator, Normalization, Predictor, pointnet2
from flowkit.model import encoder as encoder_module
from flowkit.model.encoder import _nanmedian_rows, cloud_motion, real_mask
from flowkit.train.synthetic import tiny_model_config

B, N, K, H = 2, 96, 8, 4
NORM = Normalization(mean=(0.001, 0.0, -0.001, 0.2), std=(0.002, 0.003, 0.001, 0.3))


def _random_model(**changes) -> ContactFlowGenerator:
    """Every weight random (the zero-initialised adaLN-Zero and head layers too, so nothing hides)."""
    torch.manual_seed(0)
    m = ContactFlowGenerator(tiny_model_config(horizon=H, cloud_tokens=16, motion_scale_m=0.001, **changes), NORM)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return m.eval()


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    prev = torch.randn(B, N, 3, generator=g) * 0.01
    now = prev + torch.tensor([0.004, -0.001, 0.002])  # beyond the point spacing: the aligned cue's search matters
    return prev, now, now[:, :K].clone()


def _reference_integrate(m: ContactFlowGenerator, cond, noise: torch.Tensor, steps: int):
    """Eq. 9 the plain way: the whole velocity field, time embedding and keys/values included, at every step."""
    y, dt = noise, 1.0 / steps
    for i in range(steps):
        y = y + dt * m.velocity(y, torch.full((y.shape[0],), i * dt), cond)
    out = m.unstandardize(y)
    return out[..., :3], out[..., 3].clamp(0.0, 1.0)


def test_fused_velocity_equals_the_velocity_field_at_every_step():
    m = _random_model()
    prev, now, q = _inputs()
    known = torch.ones(B, K)
    known[0, :3] = 0  # never-seen queries: the attention key masks are on
    y = torch.randn(B, K, H, 4, generator=torch.Generator().manual_seed(1))
    taus = torch.tensor([0.0, 0.3, 0.9])
    with torch.inference_mode():
        cond = m.encode(prev, now, q, query_known=known)
        assert cond.token_key_mask is not None
        fused = m.velocity.fused(cond, m.velocity.key_values(cond), taus, scale=0.5)
        for i, tau in enumerate(taus):
            want = 0.5 * m.velocity(y, tau.expand(B), cond)
            assert torch.allclose(fused(y, i), want, atol=1e-5, rtol=1e-5), i
            assert want.abs().max() > 0.1  # a non-trivial velocity


@pytest.mark.parametrize("steps", [1, 10])
def test_integrate_equals_per_step_evaluation_in_metres(steps):
    m = _random_model()
    prev, now, q = _inputs(1)
    noise = torch.randn(B, K, H, 4, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        cond = m.encode(prev, now, q)
        flow, contact = m.integrate(cond, noise, steps=steps)
        ref_flow, ref_contact = _reference_integrate(m, cond, noise, steps)
    assert torch.allclose(flow, ref_flow, atol=1e-7, rtol=0)  # std ~2 mm: 1e-7 m is float32 rounding
    assert torch.allclose(contact, ref_contact, atol=1e-5, rtol=0)
    assert ref_flow.abs().max() > 1e-3


def test_cpu_farthest_point_sample_picks_the_torch_loops_points():
    rng = np.random.default_rng(0)
    for trial in range(30):
        dtype = np.float64 if trial % 5 == 4 else np.float32
        x = torch.from_numpy((rng.normal(size=(3, 200, 3)) * 0.01).astype(dtype))
        if trial % 3 == 0:
            x[:, 40:] = x[:, :40].repeat(1, 5, 1)[:, :160]  # padding rows that repeat real points: equal distances
        if trial % 3 == 1:
            x = torch.round(x * 300) / 300  # a coarse grid: many ties
        for m in (1, 24, 200):
            assert torch.equal(pointnet2.farthest_point_sample(x, m), pointnet2._farthest_point_sample_torch(x, m))
        assert torch.equal(pointnet2.farthest_point_sample(x[:, ::7], 5), pointnet2._farthest_point_sample_torch(x[:, ::7], 5))


def test_gather_points_is_per_sample_row_indexing():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, 50, 7, generator=g)
    idx = torch.randint(0, 50, (3, 4, 5), generator=g)
    want = torch.stack([x[b][idx[b]] for b in range(3)])
    assert torch.equal(pointnet2.gather_points(x, idx), want)
    assert torch.equal(pointnet2.gather_points(x.transpose(0, 1).contiguous().transpose(0, 1), idx), want)


def _motion_cases():
    g = torch.Generator().manual_seed(4)
    for n, shift, count in ((64, 0.0003, None), (300, 0.004, None), (300, 0.03, [120, 300]), (64, 0.004, [0, 40])):
        prev = torch.randn(B, n, 3, generator=g) * 0.01
        if n == 300:
            prev = torch.round(prev * 4000) / 4000  # quantized depth: tied distances
        now = prev + shift * torch.randn(B, 1, 3, generator=g) + 2e-4 * torch.randn(B, n, 3, generator=g)
        real = None if count is None else real_mask(torch.tensor(count), n)
        if real is not None:
            real[1, 5] = False  # a patch-mask refill inside the real range
        yield prev, now, real


@pytest.mark.parametrize("at_prev", [True, False])
def test_aligned_cue_in_numpy_equals_the_torch_search_bitwise(monkeypatch, at_prev):
    for prev, now, real in _motion_cases():
        kw = {"at_prev": at_prev, "real_prev": real, "real_now": real, "align": True}
        fast = cloud_motion(prev, now, **kw)
        monkeypatch.setattr(encoder_module, "_ALIGNED_IN_NUMPY", False)
        ref = cloud_motion(prev, now, **kw)
        monkeypatch.setattr(encoder_module, "_ALIGNED_IN_NUMPY", True)
        assert torch.equal(torch.isnan(fast), torch.isnan(ref))
        assert torch.equal(fast.nan_to_num(), ref.nan_to_num())
        assert ref.nan_to_num().abs().max() > 1e-4


def test_nanmedian_rows_is_torchs_lower_median():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 10, 4)).astype(np.float32)
    x[0, :5, 0] = np.nan  # 5 left: odd
    x[1, :4, 1] = np.nan  # 6 left: even, torch takes the lower middle value
    x[2, :, 2] = np.nan  # none left: NaN
    want = torch.from_numpy(x).nanmedian(dim=1, keepdim=True).values.numpy()
    got = _nanmedian_rows(x)
    assert got.shape == (3, 1, 4) and got.dtype == np.float32
    assert np.array_equal(got, want, equal_nan=True)


def test_prediction_equals_the_reference_computation(monkeypatch):
    # The whole prediction of an aligned-cue model against the reference paths of all three.
    m = _random_model(motion_cue="aligned")
    prev, now, q = _inputs(2)
    count = np.array([60, N])
    args = (prev.numpy(), now.numpy(), q.numpy())
    fast = Predictor(m).predict(*args, seed=3, count_prev=count, count_now=count)
    monkeypatch.setattr(pointnet2, "farthest_point_sample", pointnet2._farthest_point_sample_torch)
    monkeypatch.setattr(encoder_module, "_ALIGNED_IN_NUMPY", False)
    monkeypatch.setattr(ContactFlowGenerator, "integrate", lambda self, cond, noise, steps=None, kv=None:
                        _reference_integrate(self, cond, noise, steps or self.cfg.euler_steps))
    ref = Predictor(m).predict(*args, seed=3, count_prev=count, count_now=count)
    assert np.allclose(fast[0], ref[0], atol=1e-7, rtol=0) and np.allclose(fast[1], ref[1], atol=1e-5, rtol=0)
    assert np.abs(ref[0]).max() > 1e-3
