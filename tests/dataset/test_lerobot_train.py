"""A stock LeRobot policy trains on a flowkit dataset: two ``lerobot-train`` steps of a tiny ACT on the CPU."""

from __future__ import annotations

import json
import math
import re
import subprocess

from flowkit.dataset import keys
from tests.dataset.conftest import REPO_ID
from tests.dataset.test_lerobot_dataset_viz import BIN, lerobot_env

# ACT with tiny dims; no pretrained ResNet weights (no download); pyav decoding (works without FFmpeg's shared
# libraries); no wandb, no hub push, no evaluation.
TINY_ACT = ("--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", "--policy.dim_model=16", "--policy.n_heads=2",
            "--policy.dim_feedforward=32", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
            "--policy.n_vae_encoder_layers=1", "--policy.latent_dim=4", "--policy.chunk_size=4",
            "--policy.n_action_steps=4")


def test_lerobot_train_act_two_steps(kinematic_dataset, tmp_path):
    out = tmp_path / "train"
    cmd = [str(BIN / "lerobot-train"), f"--dataset.repo_id={REPO_ID}", f"--dataset.root={kinematic_dataset}",
           "--dataset.video_backend=pyav", *TINY_ACT, "--steps=2", "--batch_size=2", "--num_workers=0",
           "--eval_freq=0", "--log_freq=1", "--save_freq=2", "--save_checkpoint=true", "--wandb.enable=false",
           f"--output_dir={out}", "--seed=0"]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, env=lerobot_env(tmp_path), timeout=300)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    losses = [float(v) for v in re.findall(r"step:\d+ .*?loss:([-+0-9.e]+)", log)]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), log[-2000:]
    config = json.loads((out / "checkpoints" / "000002" / "pretrained_model" / "config.json").read_text())
    # the policy was built from the dataset's features: both stereo images, the state, and the action
    assert {keys.IMAGE_LEFT, keys.IMAGE_RIGHT, keys.STATE} <= set(config["input_features"])
    assert config["input_features"][keys.STATE]["shape"] == [16]
    assert config["output_features"][keys.ACTION]["shape"] == [16]
