"""The plumbing the baseline trainers share (:mod:`flowkit.train.dp3`, :mod:`flowkit.train.idm`).

Each baseline family keeps its own config, table, model and loss in its module; what is common lives here: the
training preset's ``family`` routing, the LeRobot dataset's kinematics columns, the run folder (refusing to
overwrite), the AdamW + cosine training loop, the atomic checkpoint write and the checkpoint's resolution and
format check. A :class:`BaselineFiles` names, per family, the files, the format string and the retrain hints that
the messages quote. The checkpoint layout is ``{"meta": {"format": ..., ...}, "config": ..., "state_dict": ...}``.
"""

from __future__ import annotations

import importlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import yaml

from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.model.config import Config, _check
from flowkit.train.config import preset_path, read_yaml_mapping

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BaselineFiles:
    """What one baseline family writes and how its messages name it."""

    family: str
    """The training YAML's ``family`` (``dp3``)."""
    label: str
    """The name in messages (``DP3``)."""
    checkpoint_file: str
    """The checkpoint in the run folder (``dp3.pt``)."""
    config_file: str
    """The resolved training config in the run folder (``dp3.yaml``)."""
    checkpoint_format: str
    """``meta['format']`` of the checkpoint (``flowkit-dp3/1``)."""
    train_command: str
    """The command that trains one, quoted when a checkpoint is missing."""
    preset: str
    """The preset quoted when a checkpoint must be retrained (``dp3_cpu``)."""


# family -> (module, preset loader, trainer): the baselines that `flowkit train --config` routes by `family`
BASELINE_TRAINERS: dict[str, tuple[str, str, str]] = {
    "dp3": ("flowkit.train.dp3", "load_dp3_preset", "train_dp3"),
    "idm": ("flowkit.train.idm", "load_idm_preset", "train_idm"),
}


def baseline_trainer(family: str) -> tuple[Callable, Callable]:
    """(preset loader ``(name_or_path, **overrides) -> config``, trainer ``config -> result``) of a baseline
    ``family`` of :data:`BASELINE_TRAINERS`."""
    if family not in BASELINE_TRAINERS:
        raise ConfigError(f"family {family!r} is not a baseline; use one of {sorted(BASELINE_TRAINERS)}")
    module, loader, trainer = BASELINE_TRAINERS[family]
    mod = importlib.import_module(module)
    return getattr(mod, loader), getattr(mod, trainer)


def preset_family(name_or_path: str | Path) -> str:
    """The ``family`` a training preset (name in ``pipelines/train/`` or YAML path) declares; ``surgflow`` when it
    declares none (the contact-flow generator) or cannot be read (the generator's loader then names the error)."""
    path = preset_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return "surgflow"
    return str(data.get("family", "surgflow")) if isinstance(data, dict) else "surgflow"


@dataclass(frozen=True, kw_only=True)
class BaselineTrainConfig(Config):
    """The fields every baseline's training config has; a family's config (``DP3TrainConfig``) sets ``FAMILY``
    and redeclares ``family``, ``name`` and ``model`` with its own defaults (their places in the YAML stay)."""

    FAMILY: ClassVar[str] = ""
    family: str = ""
    """Model family (the key that routes ``flowkit train`` to the baseline)."""
    dataset: str = ""
    """A LeRobot dataset with ``observation.state`` and ``action`` (``flowkit sim dataset`` writes them)."""
    output_dir: str = "runs"
    name: str = ""
    """The run folder is ``output_dir/name``."""
    model: Config = field(default_factory=Config)
    """The family's model config."""
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    """AdamW learning rate (cosine decay to 10 % over ``steps``)."""
    weight_decay: float = 1e-6
    seed: int = 0
    min_cloud_points: int = 8
    """Frames with fewer real cloud points are not trained on."""
    device: str = "cpu"
    """cpu, cuda or auto."""
    num_threads: int = 1
    """torch CPU threads (small tensors on shared cores: one is fastest)."""
    log_every: int = 50
    overwrite: bool = False
    """Replace an existing run folder's checkpoint (otherwise an existing one is refused)."""
    progress: bool = True

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.family == self.FAMILY, c, "family", self.family, f"use {self.FAMILY!r}")
        _check(self.steps >= 1, c, "steps", self.steps, "use >= 1")
        _check(self.batch_size >= 1, c, "batch_size", self.batch_size, "use >= 1")
        _check(self.lr > 0, c, "lr", self.lr, "use > 0")
        _check(self.min_cloud_points >= 1, c, "min_cloud_points", self.min_cloud_points, "use >= 1")
        _check(self.device in ("cpu", "cuda", "auto"), c, "device", self.device, "use cpu, cuda or auto")
        _check(self.num_threads >= 1, c, "num_threads", self.num_threads, "use >= 1")
        _check(self.log_every >= 1, c, "log_every", self.log_every, "use >= 1")

    @property
    def run_dir(self) -> Path:
        """``output_dir/name``."""
        return Path(self.output_dir) / self.name


def load_baseline_preset(config_cls, label: str, name_or_path: str | Path, overrides: dict):
    """``config_cls`` (a baseline's train config) from preset ``name_or_path`` with top-level ``overrides``."""
    path = preset_path(name_or_path)
    data = read_yaml_mapping(path, fields_of=config_cls.__name__, not_found=f"{label} training config not found")
    data.update(overrides)
    return config_cls.from_dict(data, where=str(path))


def check_features(root: str | Path, features: tuple[str, ...], fix: str) -> tuple[Path, Path, dict]:
    """(root, ``meta/info.json``, its features) of a LeRobot dataset that has every one of ``features``.

    Raises :class:`InputError` naming the file; ``fix`` follows ``features [...] missing; ``."""
    root = Path(root)
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise InputError(f"{root}: not a LeRobot dataset ({info} missing); pass the dataset root folder")
    feats = json.loads(info.read_text()).get("features", {})
    missing = [k for k in features if k not in feats]
    if missing:
        raise InputError(f"{info}: features {missing} missing; {fix}")
    return root, info, feats


@dataclass
class LeRobotColumns:
    """Columns of a LeRobot dataset, rows as stored, and the dataset's task descriptions, robot type and fps."""

    arrays: dict[str, np.ndarray]
    tasks: tuple[str, ...]
    robot_type: str
    fps: float


def read_lerobot_columns(root: Path, features: tuple[str, ...]) -> LeRobotColumns:
    """``features`` plus ``index`` and ``episode_index`` of dataset ``root``, read through
    ``LeRobotDataset(video_backend="pyav")`` (no frame is decoded)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from flowkit.dataset.backend import local_lerobot

    with local_lerobot():
        ds = LeRobotDataset(root.name, root=root, video_backend="pyav")
        cols = [*features, "index", "episode_index"]
        arr = {k: np.asarray(v) for k, v in ds.hf_dataset.select_columns(cols).with_format("numpy")[:].items()}
        return LeRobotColumns(arrays=arr, tasks=tuple(str(t) for t in ds.meta.tasks.index),
                              robot_type=str(ds.meta.robot_type or ""), fps=float(ds.fps))


def check_state(state: np.ndarray, info: Path) -> np.ndarray:
    """``state`` (F, 8 * n_arms); raises :class:`InputError` naming ``info`` otherwise."""
    if state.ndim != 2 or state.shape[1] % len(keys.STATE_NAMES_PER_ARM):
        raise InputError(f"{info}: {keys.STATE} must be (8 * n_arms,) per frame, got {state.shape[1:]}")
    return state


def n_arms_of(state: np.ndarray) -> int:
    """Arms of an (F, 8 * n_arms) state table."""
    return state.shape[1] // len(keys.STATE_NAMES_PER_ARM)


def claim_run(cfg, files: BaselineFiles, article: str) -> Path:
    """``cfg.run_dir / files.checkpoint_file``, refused when it exists (without ``cfg.overwrite``) or when
    ``cfg.dataset`` is empty; ``article``: ``a``/``an`` before the label in the message."""
    ckpt = cfg.run_dir / files.checkpoint_file
    if ckpt.exists() and not cfg.overwrite:
        raise InputError(f"{ckpt}: {article} {files.label} checkpoint is already there; pass --overwrite or "
                         "another --out")
    if not cfg.dataset:
        raise ConfigError(f"{type(cfg).__name__}.dataset is empty; pass the dataset folder (flowkit train DS ...)")
    return ckpt


def device_of(cfg) -> torch.device:
    """The torch device of ``cfg.device`` (cpu, cuda or auto); cuda without a GPU is refused."""
    name = cfg.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{type(cfg).__name__}.device = 'cuda' but no CUDA device is available; use cpu or auto")
    return torch.device(name)


@dataclass
class BaselineTrainResult:
    """What a baseline's training run did."""

    run_dir: Path
    checkpoint: Path
    losses: list[float]
    """Training loss at every step."""
    samples_per_s: float
    """Training throughput (samples per wall second, batch gathering included)."""


def fit(model: torch.nn.Module, cfg, rows: np.ndarray, batch_loss: Callable[[np.ndarray], torch.Tensor],
        tag: str) -> tuple[list[float], float]:
    """``cfg.steps`` AdamW steps (cosine decay to 10 %, gradients clipped to norm 1) on batches of ``rows`` drawn
    with ``default_rng(cfg.seed)``; ``batch_loss(rows)`` is the family's loss. Returns (loss per step, wall s)."""
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(s, cfg.steps) / cfg.steps)))
    rng = np.random.default_rng(cfg.seed)
    losses: list[float] = []
    t0 = time.perf_counter()
    model.train()
    for step in range(cfg.steps):
        loss = batch_loss(rng.choice(rows, size=cfg.batch_size, replace=len(rows) < cfg.batch_size))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if cfg.progress and (step + 1) % cfg.log_every == 0:
            log.info("%s step %d/%d loss %.4f", tag, step + 1, cfg.steps, np.mean(losses[-cfg.log_every:]))
    return losses, time.perf_counter() - t0


def jaw_thresholds(action: np.ndarray) -> list[float | None]:
    """Per arm, the jaw angle (rad) below which a predicted action closes the jaw: halfway between the smallest
    and largest recorded jaw angle; None for an arm whose jaw never moved (its jaw is never commanded)."""
    jaw = action.reshape(len(action), -1, len(keys.STATE_NAMES_PER_ARM))[..., -1]
    lo, hi = jaw.min(0), jaw.max(0)
    return [float((a + b) / 2) if b - a > 1e-3 else None for a, b in zip(lo, hi)]


def write_run(cfg, files: BaselineFiles, ckpt: Path, meta: dict, model: torch.nn.Module) -> None:
    """Write ``ckpt`` (``meta``, ``cfg.model`` and the CPU weights; through a temp file) and the resolved config."""
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    tmp = ckpt.with_suffix(".tmp")
    torch.save({"meta": meta, "config": cfg.model.to_dict(), "state_dict": model.cpu().state_dict()}, tmp)
    tmp.replace(ckpt)
    (cfg.run_dir / files.config_file).write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def resolve_run_checkpoint(files: BaselineFiles, path: str | Path) -> Path:
    """The checkpoint file of a run folder (or the file itself); raises :class:`InputError` naming the fix."""
    p = Path(path)
    f = p / files.checkpoint_file if p.is_dir() else p
    if not f.is_file():
        raise InputError(f"{p}: no {files.label} checkpoint ({files.checkpoint_file}); train one with "
                         f"`{files.train_command}`")
    return f


def read_run(files: BaselineFiles, path: str | Path) -> tuple[Path, dict]:
    """(checkpoint file, its dict) of a run folder or checkpoint file: a ``weights_only`` load on the CPU, refused
    unless its ``meta['format']`` is ``files.checkpoint_format``."""
    f = resolve_run_checkpoint(files, path)
    try:
        blob = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise InputError(f"{f}: not a readable {files.label} checkpoint ({type(exc).__name__}: {exc}); "
                         "retrain") from exc
    if not isinstance(blob, dict) or blob.get("meta", {}).get("format") != files.checkpoint_format:
        raise InputError(f"{f}: not a {files.checkpoint_format} checkpoint; retrain with flowkit train --config "
                         f"{files.preset}")
    return f, blob


def read_run_meta(files: BaselineFiles, path: str | Path) -> tuple[Path, dict]:
    """(checkpoint file, what it was trained on: ``meta``) of a run folder or checkpoint file (:func:`read_run`)."""
    f, blob = read_run(files, path)
    return f, blob["meta"]


def load_weights(model: torch.nn.Module, state_dict: dict, f: Path) -> torch.nn.Module:
    """``model`` with checkpoint ``f``'s ``state_dict``, in eval mode; a size mismatch names the file."""
    try:
        model.load_state_dict(state_dict)
    except RuntimeError as exc:
        raise InputError(f"{f}: weights disagree with the recorded sizes ({exc}); retrain") from exc
    return model.eval()
