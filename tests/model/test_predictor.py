"""The Predictor facade: checkpoint round trip, batching, seeds, regression artifact, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flowkit.errors import InputError
from flowkit.model import ContactFlowGenerator, ModelConfig, Normalization, Predictor
from flowkit.model.checkpoint import EMA_FILE, LATEST_FILE, write_model_files
from flowkit.model.config import LEGACY_MODEL_FIELDS
from flowkit.train.synthetic import tiny_model_config

DATA = Path(__file__).parent / "data" / "predictor_regression.npz"
N, K, H = 64, 8, 4


@pytest.fixture()
def model():
    torch.manual_seed(0)
    m = ContactFlowGenerator(tiny_model_config(cloud_tokens=16), Normalization(mean=(0, 0, 0, 0.1), std=(0.002, 0.002, 0.002, 0.3)))
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return m.eval()


@pytest.fixture()
def inputs():
    rng = np.random.default_rng(0)
    prev = (rng.normal(size=(N, 3)) * 0.02).astype(np.float32)
    return prev, prev + np.float32(0.001), prev[:K].copy()


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path, model, inputs):
    write_model_files(tmp_path / "step_000001", model)
    (tmp_path / LATEST_FILE).write_text("step_000001\n")
    direct = Predictor(model).predict(*inputs, seed=5)
    for path in (tmp_path / "step_000001", tmp_path):  # a step folder, or a folder with `latest`
        loaded = Predictor.from_checkpoint(path).predict(*inputs, seed=5)
        assert np.array_equal(direct[0], loaded[0]) and np.array_equal(direct[1], loaded[1])


def test_from_checkpoint_prefers_ema_weights(tmp_path, model, inputs):
    ema = ContactFlowGenerator(model.cfg, model.normalization).eval()  # different (fresh) weights
    write_model_files(tmp_path, model, ema=ema)
    a = Predictor.from_checkpoint(tmp_path).predict(*inputs, seed=1)
    b = Predictor.from_checkpoint(tmp_path, use_ema=False).predict(*inputs, seed=1)
    assert np.array_equal(b[0], Predictor(model).predict(*inputs, seed=1)[0])
    assert not np.array_equal(a[0], b[0])
    assert (tmp_path / EMA_FILE).is_file()


def test_predict_shapes_batched_and_unbatched(model, inputs):
    p = Predictor(model)
    flow, contact = p.predict(*inputs, seed=0)
    assert flow.shape == (K, H, 3) and contact.shape == (K, H) and flow.dtype == np.float32
    prev, now, q = inputs
    bflow, bcontact = p.predict(np.stack([prev, prev]), np.stack([now, now]), q, seed=0)
    assert bflow.shape == (2, K, H, 3) and bcontact.shape == (2, K, H)
    assert np.allclose(bflow[0], flow, atol=1e-5)  # batch item 0 sees the same noise as the unbatched call
    assert 0.0 <= contact.min() and contact.max() <= 1.0


def test_seed_controls_the_sample(model, inputs):
    p = Predictor(model)
    assert np.array_equal(p.predict(*inputs, seed=1)[0], p.predict(*inputs, seed=1)[0])
    assert not np.array_equal(p.predict(*inputs, seed=1)[0], p.predict(*inputs, seed=2)[0])


def test_noise_scale_is_the_sampling_temperature(model, inputs):
    p = Predictor(model)
    zero = p.predict(*inputs, noise=np.zeros((K, H, 4), np.float32))
    for seed in (1, 2):  # 0: integrate from the prior's mean, whatever the seed
        a = p.predict(*inputs, seed=seed, noise_scale=0.0)
        assert np.array_equal(a[0], zero[0]) and np.array_equal(a[1], zero[1])
    half = p.predict(*inputs, seed=1, noise_scale=0.5)[0]
    g = torch.Generator().manual_seed(1)
    assert np.array_equal(half, p.predict(*inputs, noise=0.5 * torch.randn((1, K, H, 4), generator=g))[0])
    assert np.array_equal(p.predict(*inputs, seed=1, noise_scale=1.0)[0], p.predict(*inputs, seed=1)[0])
    with pytest.raises(InputError, match="noise_scale must be a finite number >= 0"):
        p.predict(*inputs, seed=1, noise_scale=-0.1)


def test_predictor_reproduces_the_regression_artifact():
    d = np.load(DATA)
    # written before motion_cue/query_state existed: loads with the behaviour it was made with
    cfg = ModelConfig.from_dict({**LEGACY_MODEL_FIELDS, **json.loads(str(d["config"]))})
    norm = d["norm"].tolist()
    m = ContactFlowGenerator(cfg, Normalization(mean=tuple(norm[:4]), std=tuple(norm[4:])))
    m.load_state_dict({k[2:]: torch.from_numpy(d[k]) for k in d.files if k.startswith("w/")})
    flow, contact = Predictor(m).predict(d["cloud_prev"], d["cloud_now"], d["queries"], noise=d["noise"])
    assert np.allclose(flow, d["flow"], atol=1e-6, rtol=1e-4)
    assert np.allclose(contact, d["contact"], atol=1e-5)
    assert np.abs(d["flow"]).max() > 1e-3  # the artifact holds a non-trivial prediction
    assert DATA.stat().st_size < 100_000


@pytest.mark.parametrize(
    "prev, now, q, match",
    [
        (np.zeros((N, 2)), np.zeros((N, 2)), np.zeros((K, 3)), "cloud_prev must be"),
        (np.zeros((N, 3)), np.zeros((N + 1, 3)), np.zeros((K, 3)), "same shape"),
        (np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((K,)), "queries must be"),
        (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((K, 3)), "empty"),
        (np.full((N, 3), np.nan), np.zeros((N, 3)), np.zeros((K, 3)), "NaN"),
        (np.zeros((2, N, 3)), np.zeros((2, N, 3)), np.zeros((3, K, 3)), "batch"),
    ],
)
def test_bad_inputs_raise_clear_errors(model, prev, now, q, match):
    with pytest.raises(InputError, match=match):
        Predictor(model).predict(prev, now, q)


def test_bad_noise_shape(model, inputs):
    with pytest.raises(InputError, match=r"noise must be \(1, 8, 4, 4\)"):
        Predictor(model).predict(*inputs, noise=np.zeros((K, H, 3)))


def test_from_checkpoint_errors_name_the_path(tmp_path, model):
    with pytest.raises(InputError, match="not a checkpoint"):
        Predictor.from_checkpoint(tmp_path / "nothing")
    write_model_files(tmp_path / "ck", model)
    (tmp_path / "ck" / "normalization.json").unlink()
    with pytest.raises(InputError, match="normalization.json"):
        Predictor.from_checkpoint(tmp_path / "ck")
    write_model_files(tmp_path / "ck2", model)
    (tmp_path / "ck2" / "config.yaml").write_text("model:\n  width: 64\n  horizon: 4\n")
    with pytest.raises(InputError, match="do not match"):
        Predictor.from_checkpoint(tmp_path / "ck2")
