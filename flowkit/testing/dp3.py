"""A tiny DP3 setup for tests: two short low-resolution needle_pickup recordings, their true-label dataset (with
the recorded kinematics) and DP3 and SurgFlow+IDM training configs small enough for a few seconds on one core."""

from __future__ import annotations

from pathlib import Path

TINY_FRAMES = 12
TINY_POINTS = 64


def record_tiny_dataset(root: Path, *, episodes: int = 2, frames: int = TINY_FRAMES) -> tuple[Path, Path]:
    """``flowkit sim record`` (64x48, ``frames`` frames) then ``flowkit sim dataset`` (K 8, N 64, H 4) under
    ``root``; returns (recordings folder, dataset folder)."""
    from flowkit.dataset.config import DatasetWriterConfig
    from flowkit.sim.record import RecordConfig, record
    from flowkit.sim.truth_dataset import TruthDatasetConfig, write_truth_dataset

    rec, ds = Path(root) / "recordings", Path(root) / "ds"
    record(RecordConfig(task="needle_pickup", episodes=episodes, out=rec, resolution=(64, 48), max_frames=frames))
    write_truth_dataset(rec, ds, TruthDatasetConfig(num_queries=8, num_points=TINY_POINTS, horizon=4,
                                                    writer=DatasetWriterConfig(parallel_encoding=False)))
    return rec, ds


def tiny_dp3_config(dataset: Path, out: Path, **changes):
    """A :class:`~flowkit.train.dp3.DP3TrainConfig` of a small DP3 (H_a 8, n_act 4) writing ``out/dp3``."""
    from flowkit.model.dp3 import DP3Config
    from flowkit.train.dp3 import DP3TrainConfig

    model = DP3Config(horizon=8, n_act=4, encoder_dims=(16, 32, 64), feature_dim=16, num_points=32, hidden=256, depth=2,
                      step_embed_dim=16, inference_steps=5)  # hidden >= H_a * D (8 * 16): the noise is learnable
    base = {"dataset": str(dataset), "output_dir": str(out), "name": "dp3", "steps": 40, "batch_size": 16,
            "lr": 1e-3, "progress": False, "model": model}
    base.update(changes)
    return DP3TrainConfig(**base)


def tiny_idm_config(dataset: Path, out: Path, generator: Path, **changes):
    """An :class:`~flowkit.train.idm.IDMTrainConfig` of a small IDM (H_a 8, n_act 4) writing ``out/idm``, paired
    with ``generator`` (e.g. :func:`flowkit.testing.checkpoints.write_tiny_checkpoint`, whose H 4 is the tiny
    dataset's)."""
    from flowkit.model.idm import IDMConfig
    from flowkit.train.idm import IDMTrainConfig

    model = IDMConfig(horizon=8, n_act=4, query_dims=(32, 32), hidden=64, depth=2)
    base = {"dataset": str(dataset), "generator": str(generator), "output_dir": str(out), "name": "idm",
            "steps": 40, "batch_size": 16, "lr": 1e-3, "progress": False, "model": model}
    base.update(changes)
    return IDMTrainConfig(**base)
