"""Training the DP3 baseline (:mod:`flowkit.model.dp3`) on the recorded kinematics of a flowkit dataset.

``flowkit train DS --config pipelines/train/dp3_cpu.yaml --out runs/dp3``: a training YAML whose top level says
``family: dp3`` is a :class:`DP3TrainConfig` and runs :func:`train_dp3` instead of the contact-flow trainer.

Samples (one per frame t): the object cloud P_t (``observation.pointcloud``, N rows, ``observation.pointcloud_count``
real), the state s_t (``observation.state``) and the chunk ``action[t : t + H_a]`` (each the next frame's state;
past an episode's end the last action repeats, as Diffusion Policy pads). The dataset is read only through
``LeRobotDataset`` (``video_backend="pyav"``; no frame is decoded).

The run folder holds ``dp3.pt`` (weights, normalisation, and what the checkpoint was trained on: the dataset's
task descriptions, robot type, arm count, state size, N and fps) and ``dp3.yaml``, the resolved config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from flowkit.dataset import keys
from flowkit.errors import InputError
from flowkit.model.dp3 import DP3, DP3Config, downsample_cloud
from flowkit.train import baselines

FAMILY = "dp3"
CHECKPOINT_FILE = "dp3.pt"
CONFIG_FILE = "dp3.yaml"
CHECKPOINT_FORMAT = "flowkit-dp3/1"
DP3_FEATURES: tuple[str, ...] = (keys.POINTCLOUD, keys.POINTCLOUD_COUNT, keys.STATE, keys.ACTION)
FILES = baselines.BaselineFiles(
    family=FAMILY, label="DP3", checkpoint_file=CHECKPOINT_FILE, config_file=CONFIG_FILE,
    checkpoint_format=CHECKPOINT_FORMAT, preset="dp3_cpu",
    train_command="flowkit train DS --config pipelines/train/dp3_cpu.yaml --out runs/dp3")
preset_family = baselines.preset_family  # kept here: callers import it from flowkit.train.dp3


@dataclass(frozen=True, kw_only=True)
class DP3TrainConfig(baselines.BaselineTrainConfig):
    """A DP3 training run (``family: dp3`` in a training YAML); the other fields are
    :class:`~flowkit.train.baselines.BaselineTrainConfig`'s."""

    FAMILY: ClassVar[str] = FAMILY
    family: str = FAMILY
    """Model family; ``dp3`` (the key that routes ``flowkit train`` here)."""
    name: str = "dp3"
    """The run folder is ``output_dir/name``."""
    model: DP3Config = field(default_factory=DP3Config)


def load_dp3_preset(name_or_path: str | Path, **overrides: object) -> DP3TrainConfig:
    """A DP3 preset by name (``dp3_cpu``) or YAML path, with top-level ``overrides`` applied."""
    return baselines.load_baseline_preset(DP3TrainConfig, "DP3", name_or_path, overrides)


@dataclass
class DP3Table:
    """The dataset's DP3 columns in memory, rows in ``index`` order."""

    cloud: np.ndarray  # (F, N, 3) float32, metres, object frame
    count: np.ndarray  # (F,) int64
    state: np.ndarray  # (F, S) float32
    action: np.ndarray  # (F, S) float32
    episode: np.ndarray  # (F,) int64
    tasks: tuple[str, ...]
    """Task descriptions of the dataset (``meta/tasks.parquet``)."""
    robot_type: str
    fps: float
    root: Path

    def chunk_rows(self, rows: np.ndarray, horizon: int) -> np.ndarray:
        """(B, horizon) rows of ``action[t : t + horizon]`` for frame rows ``rows``, clamped to each episode's end."""
        last = np.zeros(len(self.episode), dtype=np.int64)
        for e in np.unique(self.episode):
            idx = np.flatnonzero(self.episode == e)
            last[idx] = idx[-1]
        r = np.asarray(rows, dtype=np.int64)[:, None] + np.arange(horizon)[None]
        return np.minimum(r, last[np.asarray(rows, dtype=np.int64)][:, None])


def load_dp3_table(root: str | Path) -> DP3Table:
    """Open ``root`` with ``LeRobotDataset(video_backend="pyav")`` and read the DP3 columns.

    Raises :class:`InputError` naming the file and the fix when the dataset lacks the action labels."""
    root, info, _ = baselines.check_features(
        root, DP3_FEATURES, "DP3 trains on the recorded kinematics: write the dataset with `flowkit sim dataset "
        "RECORDINGS --out DS` from recordings with gt/ (dataset include_actions on)")
    cols = baselines.read_lerobot_columns(root, DP3_FEATURES)
    arr = cols.arrays
    if len(arr["index"]) == 0:
        raise InputError(f"{root}: the dataset has no frames; record or export at least one episode")
    order = np.argsort(arr["index"], kind="stable")
    state = baselines.check_state(arr[keys.STATE][order].astype(np.float32), info)
    return DP3Table(cloud=arr[keys.POINTCLOUD][order].astype(np.float32),
                    count=arr[keys.POINTCLOUD_COUNT].reshape(-1)[order].astype(np.int64), state=state,
                    action=arr[keys.ACTION][order].astype(np.float32),
                    episode=arr["episode_index"].reshape(-1)[order].astype(np.int64), tasks=cols.tasks,
                    robot_type=cols.robot_type, fps=cols.fps, root=root)


@dataclass
class DP3TrainResult(baselines.BaselineTrainResult):
    """What :func:`train_dp3` did."""


def build_dp3(cfg: DP3Config, table: DP3Table) -> DP3:
    """A fresh DP3 with the min-max normalisation of ``table``'s state and action."""
    s, a = table.state, table.action
    return DP3(cfg, s.shape[1], a.shape[1], state_low=torch.from_numpy(s.min(0)),
               state_high=torch.from_numpy(s.max(0)), action_low=torch.from_numpy(a.min(0)),
               action_high=torch.from_numpy(a.max(0)))


def train_dp3(cfg: DP3TrainConfig) -> DP3TrainResult:
    """Train DP3 on ``cfg.dataset`` and write ``run_dir/dp3.pt`` and ``run_dir/dp3.yaml``."""
    ckpt = baselines.claim_run(cfg, FILES, "a")
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    table = load_dp3_table(cfg.dataset)
    rows = np.flatnonzero(table.count >= cfg.min_cloud_points)
    if rows.size == 0:
        raise InputError(f"{table.root}: no frame has >= {cfg.min_cloud_points} cloud points "
                         f"({keys.POINTCLOUD_COUNT}); lower min_cloud_points or check the clouds")
    dev = baselines.device_of(cfg)
    m = cfg.model.num_points
    cloud = np.zeros((len(table.count), m, 3), np.float32)
    count = np.zeros(len(table.count), np.int64)
    for r in rows:  # once per frame: the encoder's M rows (the deploy policy applies the same rule)
        cloud[r], count[r] = downsample_cloud(table.cloud[r], int(table.count[r]), m)
    model = build_dp3(cfg.model, table).to(dev)
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)
    t = (lambda x: torch.from_numpy(x).to(dev))

    def batch_loss(b: np.ndarray) -> torch.Tensor:
        chunk = table.chunk_rows(b, cfg.model.horizon)
        return model.loss(t(cloud[b]), t(count[b]), t(table.state[b]), t(table.action[chunk]), generator=gen)

    losses, wall = baselines.fit(model, cfg, rows, batch_loss, FAMILY)
    meta = {"format": CHECKPOINT_FORMAT, "dataset": str(Path(cfg.dataset).resolve()), "tasks": list(table.tasks),
            "robot_type": table.robot_type, "n_arms": baselines.n_arms_of(table.state),
            "state_dim": int(table.state.shape[1]), "action_dim": int(table.action.shape[1]),
            "num_points": int(table.cloud.shape[1]), "fps": table.fps, "steps": cfg.steps,
            "jaw_closed_below_rad": baselines.jaw_thresholds(table.action)}
    baselines.write_run(cfg, FILES, ckpt, meta, model)
    return DP3TrainResult(run_dir=cfg.run_dir, checkpoint=ckpt, losses=losses,
                          samples_per_s=cfg.steps * cfg.batch_size / max(wall, 1e-9))


@dataclass
class DP3Checkpoint:
    """A loaded DP3 checkpoint: the model (eval mode, CPU) and what it was trained on."""

    model: DP3
    meta: dict
    path: Path


def resolve_dp3_checkpoint(path: str | Path) -> Path:
    """The ``dp3.pt`` of a run folder (or the file itself); raises :class:`InputError` naming the fix."""
    return baselines.resolve_run_checkpoint(FILES, path)


def read_dp3_meta(path: str | Path) -> tuple[Path, dict]:
    """(``dp3.pt`` path, what it was trained on: tasks, robot_type, n_arms, state_dim, num_points, fps, ...)."""
    return baselines.read_run_meta(FILES, path)


def load_dp3_checkpoint(path: str | Path) -> DP3Checkpoint:
    """Load a run folder ``runs/NAME`` (or its ``dp3.pt``) written by :func:`train_dp3`."""
    f, blob = baselines.read_run(FILES, path)
    meta, sd = blob["meta"], blob["state_dict"]
    cfg = DP3Config.from_dict(blob["config"], where=f"{f}: config")
    z = torch.zeros(meta["state_dim"]), torch.zeros(meta["action_dim"])
    model = DP3(cfg, meta["state_dim"], meta["action_dim"], state_low=z[0], state_high=z[0], action_low=z[1],
                action_high=z[1])
    baselines.load_weights(model, sd, f)
    return DP3Checkpoint(model=model, meta=meta, path=f)
