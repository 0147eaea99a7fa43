"""Fixtures of the training tests: tiny synthetic datasets and tiny configs (K=8, N=64, H=4, width 32)."""

from pathlib import Path

import pytest
import torch

from flowkit.train import AugmentConfig, DataConfig, OptimConfig, TrainConfig
from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset, tiny_model_config

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def synth_ds(tmp_path_factory) -> Path:
    """4 episodes x 16 frames."""
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "synth", SyntheticConfig(episodes=4, frames=16))


@pytest.fixture(scope="session")
def tiny_ds(tmp_path_factory) -> Path:
    """1 episode x 6 frames, no occlusion or lost tracks: for overfitting."""
    cfg = SyntheticConfig(episodes=1, frames=6, occlusion_prob=0.0, lost_prob=0.0, seed=3)
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "tiny", cfg)


def tiny_train_config(dataset: Path, out: Path, **changes) -> TrainConfig:
    """A fast single-thread CPU config over ``dataset``, writing into ``out``."""
    base = dict(
        dataset=str(dataset), name="run", output_dir=str(out), model=tiny_model_config(), steps=20, batch_size=8,
        eval_every=10, checkpoint_every=10, log_every=5, progress=False, num_threads=1,
        optim=OptimConfig(lr=1e-3, warmup_steps=5), data=DataConfig(val_fraction=0.25),
        augment=AugmentConfig(num_patches=8),
    )
    base.update(changes)
    return TrainConfig(**base)
