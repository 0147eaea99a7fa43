"""SurgFlow+IDM's inverse dynamics model (flowkit.model.idm, flowkit.train.idm): the query pooling, a known linear
answer, and training on a tiny dataset."""

import numpy as np
import pytest
import torch

from flowkit.errors import ConfigError, InputError
from flowkit.model.idm import IDMConfig, InverseDynamicsModel, QueryPooling
from flowkit.testing.checkpoints import write_tiny_checkpoint
from flowkit.testing.dp3 import record_tiny_dataset, tiny_idm_config
from flowkit.train.dp3 import preset_family
from flowkit.train.idm import load_idm_checkpoint, load_idm_preset, load_idm_table, train_idm

torch.set_num_threads(1)


def _inputs(g: torch.Generator, b: int, k: int, h: int):
    q = torch.rand(b, k, 3, generator=g) * 0.04 - 0.02
    flow = torch.randn(b, k, h, 3, generator=g) * 0.005
    contact = (torch.rand(b, k, 1, generator=g) < 0.4).float().expand(b, k, h).contiguous()
    contact[:, 0] = 1.0  # at least one query in contact
    valid = torch.ones(b, k)
    return q, flow, contact, valid


def test_pooling_is_permutation_invariant_and_ignores_invalid_queries():
    torch.manual_seed(0)
    pool = QueryPooling(4, (16, 16)).eval()
    g = torch.Generator().manual_seed(0)
    q, flow, contact, valid = _inputs(g, 2, 6, 4)
    f = pool(q, flow, contact, valid)
    perm = torch.randperm(6)
    torch.testing.assert_close(pool(q[:, perm], flow[:, perm], contact[:, perm], valid[:, perm]), f)
    # two more queries marked invalid, with wild values and full contact: the feature does not move
    q2 = torch.cat([q, 5 * torch.ones(2, 2, 3)], 1)
    flow2 = torch.cat([flow, 9 * torch.ones(2, 2, 4, 3)], 1)
    c2 = torch.cat([contact, torch.ones(2, 2, 4)], 1)
    v2 = torch.cat([valid, torch.zeros(2, 2)], 1)
    torch.testing.assert_close(pool(q2, flow2, c2, v2), f)
    assert not torch.allclose(pool(q2, flow2, c2, torch.ones(2, 8)), f)  # were they valid, they would count
    # where the contact is matters: the same queries with the contact moved to another query give another feature
    assert not torch.allclose(pool(q, flow, contact.roll(1, dims=1), valid), f)
    assert f.shape == (2, 32)


def test_idm_learns_a_known_linear_inverse_dynamics():
    """actions[h] = state + the contact-weighted mean flow of step h (positions; quaternion and jaw unchanged)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    k, h, s_dim = 6, 4, 8

    def batch(b):
        q, flow, contact, valid = _inputs(g, b, k, h)
        valid[:, -1] = 0.0  # the last query is invalid: not part of the answer
        state = torch.cat([torch.rand(b, 3, generator=g) * 0.02, torch.tensor([[0.0, 0, 0, 1, 0.5]]).expand(b, 5)], 1)
        w = contact[..., 0] * valid  # (B, K)
        mean_flow = (w[:, :, None, None] * flow).sum(1) / w.sum(1)[:, None, None]  # (B, H, 3)
        actions = state[:, None, :].repeat(1, h, 1)
        actions[..., :3] += mean_flow
        return state, q, flow, contact, valid, actions

    fit = batch(4096)
    d = fit[5] - fit[0][:, None]
    model = InverseDynamicsModel(IDMConfig(horizon=h, n_act=2, query_dims=(64, 64), hidden=128, depth=2), h, s_dim,
                                 s_dim, state_low=fit[0].min(0).values, state_high=fit[0].max(0).values,
                                 delta_low=d.min(0).values, delta_high=d.max(0).values)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(400):
        b = batch(64)
        loss = model.loss(*b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    state, q, flow, contact, valid, actions = batch(512)
    pred = model.actions(state, q, flow, contact, valid)
    err = (pred - actions)[..., :3].pow(2).mean().sqrt()
    scale = (actions - state[:, None])[..., :3].pow(2).mean().sqrt()  # about 3 mm
    assert err < 0.15 * scale, (float(err), float(scale))  # about 0.1 on three seeds
    # the contact weighting was learnt: the plain mean flow of the valid queries is much further off
    plain = (valid[:, :, None, None] * flow).sum(1) / valid.sum(1)[:, None, None]
    assert (plain - (actions - state[:, None])[..., :3]).pow(2).mean().sqrt() > 3 * err
    torch.testing.assert_close(pred[..., 3:], actions[..., 3:], atol=1e-5, rtol=0)  # constant dims stay exact
    # a live value of a dimension that never moved in training (here the jaw) does not change the predicted deltas
    moved = state.clone()
    moved[:, 7] += 0.3
    torch.testing.assert_close(model.actions(moved, q, flow, contact, valid) - moved[:, None], pred - state[:, None])


def test_config_names_the_bad_field():
    with pytest.raises(ConfigError, match="n_act"):
        IDMConfig(horizon=4, n_act=5)
    with pytest.raises(ConfigError, match="flow_scale_m"):
        IDMConfig(flow_scale_m=0.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("idm")
    _, ds = record_tiny_dataset(root, episodes=1)
    return ds, write_tiny_checkpoint(root / "gen")


def test_training_on_the_tiny_dataset_writes_a_checkpoint_that_loads(tiny, tmp_path):
    ds, gen = tiny
    table = load_idm_table(ds)
    assert table.flow.shape[1:] == (8, 4, 3) and table.state.shape[1] == 16  # K 8, H 4; dvrk: two arms
    np.testing.assert_array_equal(table.chunk_rows(np.array([0, 10, 11]), 3), [[0, 1, 2], [10, 11, 11], [11, 11, 11]])
    res = train_idm(tiny_idm_config(ds, tmp_path, gen, steps=40))
    assert np.mean(res.losses[-10:]) < 0.5 * np.mean(res.losses[:5]), res.losses
    assert res.samples_per_s > 0 and (res.run_dir / "idm.yaml").is_file()
    ck = load_idm_checkpoint(res.run_dir)
    assert ck.meta["flow_horizon"] == 4 and ck.meta["n_arms"] == 2 and ck.meta["generator"] == str(gen.resolve())
    assert ck.meta["tasks"] == ["Pick up the suture needle and carry it to the green target."]
    rows = np.flatnonzero(table.sample_valid)[:4]
    t = torch.from_numpy
    out = ck.model.actions(t(table.state[rows]), t(table.queries[rows]), t(table.flow[rows]), t(table.contact[rows]),
                           t(table.query_valid[rows]))
    assert out.shape == (4, 8, 16) and torch.isfinite(out).all()
    # the loaded model predicts the recorded chunk closely (it was fitted on these frames)
    truth = table.action[table.chunk_rows(rows, 8)]
    assert np.abs(out.numpy() - truth)[..., :3].max() < 5e-3
    with pytest.raises(InputError, match="already there"):
        train_idm(tiny_idm_config(ds, tmp_path, gen, steps=1))


def test_the_preset_is_an_idm_config_and_bad_inputs_are_refused(tiny, tmp_path):
    ds, _ = tiny
    assert preset_family("idm_cpu") == "idm"
    cfg = load_idm_preset("idm_cpu", dataset="ds", steps=5)
    assert cfg.dataset == "ds" and cfg.steps == 5 and cfg.model.horizon == 16 and cfg.model.n_act == 4
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text('{"features": {"observation.pointcloud": {}}}')
    with pytest.raises(InputError, match="observation.state"):
        load_idm_table(tmp_path)
    (tmp_path / "meta" / "info.json").write_text('{"features": {"observation.state": {}, "action": {}}}')
    with pytest.raises(InputError, match="contact_flow"):
        load_idm_table(tmp_path)
    with pytest.raises(ConfigError, match="generator is empty"):
        train_idm(tiny_idm_config(ds, tmp_path, "", steps=1))
    long_gen = tmp_path / "gen_h8"
    from flowkit.model import ContactFlowGenerator, Normalization
    from flowkit.model.checkpoint import LATEST_FILE, write_model_files
    from flowkit.train.synthetic import tiny_model_config

    write_model_files(long_gen / "checkpoints" / "s1", ContactFlowGenerator(
        tiny_model_config(horizon=8, cloud_tokens=16), Normalization(mean=(0, 0, 0, 0.3), std=(1, 1, 1, 1))))
    (long_gen / "checkpoints" / LATEST_FILE).write_text("s1\n")
    with pytest.raises(InputError, match="predicts H = 8 steps but .* labels H = 4"):
        train_idm(tiny_idm_config(ds, tmp_path / "r", long_gen, steps=1))


def test_flowkit_train_with_the_idm_preset_trains_the_idm(tiny, tmp_path):
    from typer.testing import CliRunner

    from flowkit.cli.main import app

    ds, gen = tiny
    out = tmp_path / "runs" / "idm"
    res = CliRunner().invoke(app, ["train", str(ds), "--config", "idm_cpu", "--generator", str(gen), "--out",
                                   str(out), "--steps", "2", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "idm run:" in res.output and "samples/s" in res.output
    assert load_idm_checkpoint(out).meta["steps"] == 2
    res = CliRunner().invoke(app, ["train", str(ds), "--config", "cpu_small", "--generator", str(gen), "--out",
                                   str(tmp_path / "x")])
    assert res.exit_code == 2 and "only an IDM preset" in res.output
