"""End-to-end training: overfitting, checkpoints, exact resume (in-process and after SIGKILL), outputs."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import tiny_train_config
from safetensors.torch import load_file

from flowkit.errors import ConfigError
from flowkit.model import Predictor
from flowkit.model.checkpoint import load_generator
from flowkit.train import (
    AugmentConfig,
    DataConfig,
    OptimConfig,
    TrainConfig,
    available_presets,
    load_preset,
    train,
)
from flowkit.train.checkpoint import is_better
from flowkit.train.data import load_frame_table
from flowkit.train.trainer import METRICS_COLUMNS, evaluate, lr_factor

REPO = Path(__file__).resolve().parents[2]


def _same_weights(a: Path, b: Path) -> bool:
    wa, wb = load_file(str(a)), load_file(str(b))
    return wa.keys() == wb.keys() and all(np.array_equal(wa[k].numpy(), wb[k].numpy()) for k in wa)


def test_overfits_a_few_samples(tiny_ds, tmp_path):
    t0 = time.perf_counter()
    cfg = tiny_train_config(
        tiny_ds, tmp_path, steps=600, batch_size=6, eval_every=10_000, checkpoint_every=10_000, log_every=50,
        augment=AugmentConfig(rotation="none", mask_patches=False), data=DataConfig(val_fraction=0.0),
        optim=OptimConfig(lr=2e-3, warmup_steps=20, min_lr_ratio=0.1),
    )
    res = train(cfg)
    losses = np.array([v for _, v in res.losses])
    assert losses[:10].mean() / losses[-50:].mean() >= 10.0
    assert time.perf_counter() - t0 < 60.0
    # The sampler reproduces the memorised targets: far closer than zero motion, contact and grasp found.
    table = load_frame_table(tiny_ds)
    rows = np.arange(len(table))
    m = evaluate(load_generator(res.checkpoint, use_ema=False), table, rows, cfg, torch.device("cpu"))
    assert m["ade_mm"] < 0.3 * m["zero_ade_mm"] and m["sample_ade_mm"] < 0.5 * m["zero_ade_mm"]
    assert m["contact_f1"] > 0.8 and m["grasp_error_median_mm"] < 0.5 * m["random_grasp_error_mm"]


def test_run_layout_metrics_and_predictor(synth_ds, tmp_path):
    res = train(tiny_train_config(synth_ds, tmp_path, rerun=True))
    run = tmp_path / "run"
    ck = run / "checkpoints"
    assert (ck / "latest").read_text().strip() == "step_000020" and res.checkpoint == ck / "step_000020"
    for f in ("model.safetensors", "ema.safetensors", "training_state.pt", "config.yaml", "normalization.json"):
        assert (ck / "step_000010" / f).is_file() and (ck / "step_000020" / f).is_file()
    saved = TrainConfig.from_dict(yaml.safe_load((ck / "step_000020" / "config.yaml").read_text()))
    assert saved == tiny_train_config(synth_ds, tmp_path, rerun=True)
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == METRICS_COLUMNS
    assert [int(r["step"]) for r in rows] == [5, 10, 15, 20]
    val = [r for r in rows if r["ade_mm"]]
    assert [int(r["step"]) for r in val] == [10, 20] and float(val[-1]["ade_mm"]) > 0
    assert set(res.val_metrics) >= {"ade_mm", "fde_mm", "contact_f1", "grasp_error_mm", "grasp_error_median_mm",
                                    "sample_ade_mm", "zero_ade_mm", "random_grasp_error_mm", "val_loss"}
    assert float(val[-1]["zero_ade_mm"]) > 0 and float(val[-1]["random_grasp_error_mm"]) > 0
    assert (run / "metrics.rrd").stat().st_size > 0
    flow, contact = Predictor.from_checkpoint(run).predict(np.zeros((64, 3)) + 0.001, np.zeros((64, 3)), np.zeros((8, 3)))
    assert flow.shape == (8, 4, 3) and contact.shape == (8, 4)
    # checkpoints/best/ holds the evaluation with the lowest validation ADE (EMA weights), loadable as is
    best_row = min(val, key=lambda r: float(r["ade_mm"]))
    assert res.best == {"step": int(best_row["step"]), "metric": "ade_mm", "value": pytest.approx(float(best_row["ade_mm"]))}
    best = Predictor.from_checkpoint(ck / "best")
    step_ema = load_generator(ck / f"step_{int(best_row['step']):06d}", use_ema=True)
    for a, b in zip(best.model.state_dict().values(), step_ema.state_dict().values()):
        assert torch.equal(a, b)


def test_best_metric_direction_and_nan():
    assert is_better("ade_mm", 3.0, None) and is_better("ade_mm", 2.0, 3.0) and not is_better("ade_mm", 3.5, 3.0)
    assert is_better("contact_f1", 0.8, 0.7) and not is_better("contact_f1", 0.6, 0.7)
    assert not is_better("ade_mm", float("nan"), None) and is_better("ade_mm", 1.0, float("nan"))


def test_same_seed_same_weights(synth_ds, tmp_path):
    a = train(tiny_train_config(synth_ds, tmp_path / "a", steps=6, checkpoint_every=6))
    b = train(tiny_train_config(synth_ds, tmp_path / "b", steps=6, checkpoint_every=6))
    c = train(tiny_train_config(synth_ds, tmp_path / "c", steps=6, checkpoint_every=6, seed=1))
    assert _same_weights(a.checkpoint / "model.safetensors", b.checkpoint / "model.safetensors")
    assert not _same_weights(a.checkpoint / "model.safetensors", c.checkpoint / "model.safetensors")


def test_resume_continues_the_same_schedule(synth_ds, tmp_path):
    full = train(tiny_train_config(synth_ds, tmp_path / "full"))
    part = train(tiny_train_config(synth_ds, tmp_path / "part", stop_after_steps=10))
    assert part.step == 10 and part.checkpoint.name == "step_000010"
    rest = train(tiny_train_config(synth_ds, tmp_path / "part", resume=True))
    assert rest.step == 20 and rest.losses[0][0] == 11
    assert [v for _, v in rest.losses] == [v for _, v in full.losses[10:]]  # same data order, noise, lr
    for f in ("model.safetensors", "ema.safetensors"):
        assert _same_weights(full.checkpoint / f, rest.checkpoint / f)
    lr_full = [r["lr"] for r in csv.DictReader((tmp_path / "full/run/metrics.csv").open())]
    lr_part = [r["lr"] for r in csv.DictReader((tmp_path / "part/run/metrics.csv").open())]
    assert lr_full == lr_part


def test_resume_after_sigkill_matches_an_uninterrupted_run(synth_ds, tmp_path):
    kw = dict(steps=120, checkpoint_every=10, eval_every=1000, log_every=10, keep_checkpoints=0)
    cfg = tiny_train_config(synth_ds, tmp_path / "killed", **kw)
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(cfg.to_yaml())
    script = "import sys; from flowkit.train import TrainConfig, train; train(TrainConfig.from_yaml(sys.argv[1]))"
    proc = subprocess.Popen([sys.executable, "-c", script, str(cfg_path)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latest = tmp_path / "killed/run/checkpoints/latest"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if latest.is_file() and latest.read_text().strip() >= "step_000020":
                break
            time.sleep(0.02)
        assert proc.poll() is None, "training finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = int(latest.read_text().strip().split("_")[1])
    assert 20 <= killed_at < 120
    resumed = train(cfg.replace(resume=True))
    assert resumed.losses[0][0] == killed_at + 1
    full = train(tiny_train_config(synth_ds, tmp_path / "full", **kw))
    assert _same_weights(full.checkpoint / "model.safetensors", resumed.checkpoint / "model.safetensors")
    assert _same_weights(full.checkpoint / "ema.safetensors", resumed.checkpoint / "ema.safetensors")


def test_existing_run_folder_is_refused_unless_resume_or_overwrite(synth_ds, tmp_path):
    train(tiny_train_config(synth_ds, tmp_path, steps=2, checkpoint_every=2))
    with pytest.raises(ConfigError, match="set resume: true"):
        train(tiny_train_config(synth_ds, tmp_path, steps=2, checkpoint_every=2))
    res = train(tiny_train_config(synth_ds, tmp_path, steps=2, checkpoint_every=2, overwrite=True))
    assert res.step == 2
    with pytest.raises(ConfigError, match="pick one"):
        tiny_train_config(synth_ds, tmp_path, resume=True, overwrite=True)


def test_lr_schedule_warmup_then_cosine():
    f = [lr_factor(s, total=100, warmup=10, min_ratio=0.1) for s in range(101)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert f[100] == pytest.approx(0.1) and all(a >= b for a, b in zip(f[10:], f[11:]))


def test_presets_load_and_validate():
    names = available_presets()
    assert {"cpu_small", "paper"} <= set(names)
    from flowkit.train.dp3 import preset_family

    # baseline families (dp3, idm) have their own loaders: tests/model/test_dp3.py, tests/model/test_idm.py
    generators = [n for n in names if preset_family(n) == "surgflow"]
    assert "cpu_real" in generators and not {"dp3_cpu", "idm_cpu"} & set(generators)
    for n in generators:
        cfg = load_preset(n, dataset="ds")
        assert cfg.dataset == "ds"
    assert load_preset("paper").model.width >= load_preset("cpu_small").model.width
    with pytest.raises(ConfigError, match="known presets"):
        load_preset("nope")


def test_bad_config_values_name_field_and_source(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("steps: 0\n")
    with pytest.raises(ConfigError, match="steps"):
        TrainConfig.from_yaml(p)
    p.write_text("optim:\n  lrr: 1.0\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml\.optim: unknown field\(s\) \['lrr'\]"):
        TrainConfig.from_yaml(p)
    p.write_text("augment:\n  rotation: xyz\n")
    with pytest.raises(ConfigError, match="rotation"):
        TrainConfig.from_yaml(p)
    with pytest.raises(ConfigError, match="dataset is empty"):
        train(TrainConfig())
