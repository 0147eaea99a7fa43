"""DP3 (flowkit.model.dp3, flowkit.train.dp3): the encoder, the DDIM sampler, and training on a tiny dataset."""

import numpy as np
import pytest
import torch

from flowkit.errors import ConfigError, InputError
from flowkit.model.dp3 import DiffusionSchedule, DP3Config, PointCloudEncoder, downsample_cloud
from flowkit.testing.dp3 import TINY_POINTS, record_tiny_dataset, tiny_dp3_config
from flowkit.train.dp3 import load_dp3_checkpoint, load_dp3_preset, load_dp3_table, preset_family, train_dp3

torch.set_num_threads(1)


def test_encoder_is_permutation_invariant_and_ignores_padding_rows():
    torch.manual_seed(0)
    enc = PointCloudEncoder((16, 32, 64), 16).eval()
    real = torch.randn(1, 20, 3)
    pad = torch.cat([real, 100 * torch.randn(1, 12, 3)], dim=1)  # rows 20.. are padding: wild values
    f = enc(pad, torch.tensor([20]))
    perm = real[:, torch.randperm(20)]
    torch.testing.assert_close(enc(perm, torch.tensor([20])), f)
    torch.testing.assert_close(enc(real), f)  # no count: every row real
    assert not torch.allclose(enc(pad), f)  # the padding would change the feature if it were pooled
    assert f.shape == (1, 16)


def test_downsampling_keeps_real_rows_only():
    rng = np.random.default_rng(0)
    cloud = np.concatenate([rng.uniform(-0.01, 0.01, (40, 3)), np.full((24, 3), 9.0)])  # 40 real, 24 padding
    rows, n = downsample_cloud(cloud, 40, 16)
    assert rows.shape == (16, 3) and n == 16 and np.abs(rows).max() < 0.011  # FPS over the real rows only
    assert len({tuple(r) for r in rows}) == 16
    rows, n = downsample_cloud(cloud, 10, 16)  # fewer real rows than M: all of them, then padding
    assert n == 10 and np.allclose(rows[:10], cloud[:10]) and np.allclose(rows[10:], cloud[9])


@pytest.mark.parametrize("steps", [1, 10])
def test_ddim_with_the_true_noise_recovers_the_clean_chunk(steps):
    sched = DiffusionSchedule(100)
    x0 = torch.rand(3, 8, 16) * 1.8 - 0.9  # inside [-1, 1]: clipping leaves it alone
    x_T = torch.randn(3, 8, 16)

    def true_eps(x, k):  # the noise that makes x the marginal of x0 at step k
        a = sched.alphas_cumprod[k].reshape(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    torch.testing.assert_close(sched.sample(true_eps, x_T, steps), x0, atol=1e-5, rtol=0)
    assert sched.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    # q(x_k | x_0): at k = 0 almost x_0, at the last step almost pure noise
    assert 1 - sched.alphas_cumprod[0] < 1e-3 and sched.alphas_cumprod[-1] < 1e-3
    noise = torch.randn_like(x0)
    a = sched.alphas_cumprod[50]
    torch.testing.assert_close(sched.add_noise(x0, noise, torch.full((3,), 50)), a.sqrt() * x0 + (1 - a).sqrt() * noise)


def test_normalizer_maps_a_constant_dimension_to_zero_and_round_trips_the_others():
    from flowkit.model.dp3 import MinMaxNormalizer

    n = MinMaxNormalizer(torch.tensor([0.0, 0.25]), torch.tensor([2.0, 0.25]))  # dim 1: constant in the data
    x = torch.tensor([[1.0, 0.25], [2.0, 0.25 + 1e-5], [0.0, 0.3]])
    y = n.normalize(x)
    assert torch.allclose(y[:, 0], torch.tensor([0.0, 1.0, -1.0]))
    assert torch.all(y[:, 1] == 0)  # an idle arm's jitter is not amplified by the span's floor
    assert torch.allclose(n.unnormalize(y)[:, 0], x[:, 0]) and torch.allclose(n.unnormalize(y)[:, 1], torch.tensor(0.25))


def test_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="n_act"):
        DP3Config(horizon=4, n_act=5)
    with pytest.raises(ConfigError, match="inference_steps"):
        DP3Config(train_timesteps=10, inference_steps=20)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return record_tiny_dataset(tmp_path_factory.mktemp("dp3"), episodes=1)


def test_training_reduces_the_loss_and_writes_a_checkpoint_that_loads(tiny, tmp_path):
    _, ds = tiny
    table = load_dp3_table(ds)
    assert table.cloud.shape[1:] == (TINY_POINTS, 3) and table.state.shape[1] == 16  # dvrk: two arms
    # a chunk past the episode's end repeats its last action
    np.testing.assert_array_equal(table.chunk_rows(np.array([0, 10, 11]), 3), [[0, 1, 2], [10, 11, 11], [11, 11, 11]])
    res = train_dp3(tiny_dp3_config(ds, tmp_path, steps=100))
    first, last = np.mean(res.losses[:10]), np.mean(res.losses[-10:])
    assert last < 0.75 * first, (first, last)
    assert res.samples_per_s > 0 and (res.run_dir / "dp3.yaml").is_file()
    ck = load_dp3_checkpoint(res.run_dir)
    assert ck.meta["num_points"] == TINY_POINTS and ck.meta["n_arms"] == 2 and ck.meta["fps"] == 15.0
    assert ck.meta["tasks"] == ["Pick up the suture needle and carry it to the green target."]
    # the loaded model samples chunks in the dataset's units, near the recorded states
    b = np.arange(4)
    g = torch.Generator().manual_seed(0)
    out = ck.model.sample(torch.from_numpy(table.cloud[b]), torch.from_numpy(table.count[b]),
                          torch.from_numpy(table.state[b]), generator=g)
    assert out.shape == (4, 8, 16) and torch.isfinite(out).all()
    lo, hi = table.action.min(0), table.action.max(0)
    assert (out.numpy() >= lo - 1e-4).all() and (out.numpy() <= hi + 1e-4).all()  # clipped to the data's range
    with pytest.raises(InputError, match="already there"):
        train_dp3(tiny_dp3_config(ds, tmp_path, steps=1))


def test_the_cpu_preset_is_a_dp3_config_and_a_dataset_without_actions_is_refused(tmp_path):
    assert preset_family("dp3_cpu") == "dp3" and preset_family("cpu_small") == "surgflow"
    cfg = load_dp3_preset("dp3_cpu", dataset="ds", steps=5)
    assert cfg.dataset == "ds" and cfg.steps == 5 and cfg.model.horizon == 16 and cfg.model.n_act == 4
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text('{"features": {"observation.pointcloud": {}}}')
    with pytest.raises(InputError, match="observation.state"):
        load_dp3_table(tmp_path)


def test_flowkit_train_with_the_dp3_preset_trains_dp3(tiny, tmp_path):
    from typer.testing import CliRunner

    from flowkit.cli.main import app

    out = tmp_path / "runs" / "dp3"
    res = CliRunner().invoke(app, ["train", str(tiny[1]), "--config", "pipelines/train/dp3_cpu.yaml", "--out",
                                   str(out), "--steps", "2", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "dp3 run:" in res.output and "samples/s" in res.output
    assert load_dp3_checkpoint(out).meta["steps"] == 2
    res = CliRunner().invoke(app, ["train", str(tiny[1]), "--config", "dp3_cpu", "--out", str(out), "--steps", "1"])
    assert res.exit_code == 2 and "already there" in res.output
