"""Queries whose position is unknown: the state embedding and attention masks (ModelConfig.query_state)."""

import pytest
import torch
import yaml

from flowkit.errors import ConfigError
from flowkit.model import ModelConfig
from flowkit.model.checkpoint import CONFIG_FILE, read_model_config, write_model_files
from flowkit.model.generator import ContactFlowGenerator
from flowkit.train.synthetic import tiny_model_config

B, N, K, H = 2, 48, 6, 4


def _obs(seed=0):
    g = torch.Generator().manual_seed(seed)
    now = torch.randn(B, N, 3, generator=g) * 0.01
    q = now[:, :K].clone()
    known = torch.ones(B, K)
    known[:, -2:] = 0  # the last two queries were never seen: written at the origin
    q[:, -2:] = 0.0
    vis = known.clone()
    vis[:, 0] = 0  # query 0 hidden, held at its last known position
    return now - 0.0003, now, q, vis, known


def _velocity(model, prev, now, q, vis, known):
    torch.manual_seed(1)
    y = torch.randn(B, K, H, 4)
    tau = torch.full((B,), 0.5)
    with torch.no_grad():
        return model(prev, now, q, y, tau, query_visible=vis, query_known=known)


def _randomized(state):
    torch.manual_seed(0)
    m = ContactFlowGenerator(tiny_model_config(horizon=H, query_state=state))
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)  # adaLN-Zero starts as the identity
    return m.eval()


@pytest.mark.parametrize("state, isolated", [("mask", True), ("flag_mask", True), ("flag", False), ("none", False)])
def test_never_seen_queries_reach_the_others_only_without_the_mask(state, isolated):
    m = _randomized(state)
    prev, now, q, vis, known = _obs()
    base = _velocity(m, prev, now, q, vis, known)
    q2 = q.clone()
    q2[:, -2:] = torch.tensor([0.03, -0.02, 0.01])  # move the unknown queries anywhere
    moved = _velocity(m, prev, now, q2, vis, known)
    delta = (moved[:, :-2] - base[:, :-2]).abs().max()
    assert (delta < 1e-6) == isolated, (state, float(delta))


@pytest.mark.parametrize("state, flagged", [("flag", True), ("flag_mask", True), ("mask", False), ("none", False)])
def test_the_state_flag_tells_a_held_query_from_a_visible_one(state, flagged):
    m = _randomized(state)
    prev, now, q, vis, known = _obs()
    hidden = _velocity(m, prev, now, q, vis, known)
    shown = _velocity(m, prev, now, q, torch.ones_like(vis) * known, known)
    assert ((hidden[:, 0] - shown[:, 0]).abs().max() > 1e-4) == flagged


def test_a_sample_without_any_known_query_stays_finite():
    m = _randomized("flag_mask")
    prev, now, q, vis, _ = _obs()
    out = _velocity(m, prev, now, q, vis * 0, torch.zeros(B, K))
    assert torch.isfinite(out).all()


def test_checkpoints_written_before_the_field_load_with_the_old_behaviour(tmp_path):
    old = ContactFlowGenerator(tiny_model_config(horizon=H, query_state="none", motion_cue="nearest"))
    write_model_files(tmp_path, old)
    cfg = yaml.safe_load((tmp_path / CONFIG_FILE).read_text())
    del cfg["model"]["query_state"], cfg["model"]["motion_cue"]
    (tmp_path / CONFIG_FILE).write_text(yaml.safe_dump(cfg))
    loaded = read_model_config(tmp_path)
    assert loaded.query_state == "none" and loaded.motion_cue == "nearest" and loaded == old.cfg
    # a new config gets the documented defaults
    assert ModelConfig().query_state == "flag_mask" and ModelConfig().motion_cue == "aligned"


def test_query_state_must_be_a_known_name():
    with pytest.raises(ConfigError, match="query_state"):
        ModelConfig(query_state="hide")


def test_predictor_passes_counts_and_query_flags():
    import numpy as np

    from flowkit.model import Predictor

    m = _randomized("flag_mask")
    prev, now, q, vis, known = _obs()
    p = Predictor(m)
    noise = np.random.default_rng(0).normal(size=(K, H, 4)).astype(np.float32)
    a = p.predict(prev[0].numpy(), now[0].numpy(), q[0].numpy(), noise=noise)
    b = p.predict(prev[0].numpy(), now[0].numpy(), q[0].numpy(), noise=noise, count_prev=N, count_now=N,
                  query_visible=vis[0].numpy(), query_known=known[0].numpy())
    assert np.abs(a[0] - b[0]).max() > 1e-6  # the held / never-seen queries are told apart
    c = p.predict(prev[0].numpy(), now[0].numpy(), q[0].numpy(), noise=noise, count_prev=N, count_now=N)
    np.testing.assert_allclose(a[0], c[0], atol=1e-6)  # all rows real == no counts
