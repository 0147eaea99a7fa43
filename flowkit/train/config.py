"""Frozen configuration of a training run (``flowkit train``), and the YAML presets in ``pipelines/train/``.

:class:`TrainConfig` knows what it runs (:meth:`TrainConfig.setup` -> :func:`flowkit.train.trainer.train`);
the resolved config is saved as ``runs/NAME/config.yaml`` and into every checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import yaml

from flowkit.errors import ConfigError
from flowkit.model.config import Config, ModelConfig, _check
from flowkit.resources import data_dir

BEST_METRICS = frozenset({"", "ade_mm", "fde_mm", "grasp_error_median_mm", "grasp_error_mm", "val_loss", "contact_f1"})

PRESETS_DIR = data_dir("pipelines") / "train"
#: ``DataConfig.targets``: what the generator is trained to predict (``tool``: the Tool Flow baseline).
TARGET_KINDS: tuple[str, ...] = ("contact_flow", "tool")


@dataclass(frozen=True, kw_only=True)
class DataConfig(Config):
    """Which samples train and which validate."""

    val_fraction: float = 0.2
    """Fraction of episodes (not frames) held out for validation; at least one when there are >= 2 episodes."""
    max_val_samples: int = 256
    """Validation evaluates at most this many frames (evenly spaced over the validation episodes)."""
    min_cloud_points: int = 8
    """Frames whose observation.pointcloud_count is below this are skipped (empty or degenerate clouds)."""
    targets: Literal["contact_flow", "tool"] = "contact_flow"
    """What the generator learns: ``contact_flow`` (SurgFlow: the object queries' contact flow) or ``tool`` (the
    Tool Flow baseline: the queries are the tools' jaw midpoints, the targets their displacement and closure,
    :func:`flowkit.train.tool_flow.load_tool_frame_table`). Recorded in every checkpoint's config.yaml, so a
    deploy of one kind refuses the other."""
    tools: tuple[str, ...] = ()
    """``targets: tool`` only: the tools whose jaw midpoints are the K queries, in query order. Leave empty: the
    trainer resolves them from the dataset and the saved config records them; a non-empty value must match."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(0.0 <= self.val_fraction < 1.0, c, "val_fraction", self.val_fraction, "use a value in [0, 1)")
        _check(self.max_val_samples >= 1, c, "max_val_samples", self.max_val_samples, "use >= 1")
        _check(self.min_cloud_points >= 1, c, "min_cloud_points", self.min_cloud_points, "use >= 1")
        _check(self.targets in TARGET_KINDS, c, "targets", self.targets, f"use one of {list(TARGET_KINDS)}")
        _check(self.targets == "tool" or not self.tools, c, "tools", self.tools,
               "leave it empty unless targets: tool")


@dataclass(frozen=True, kw_only=True)
class AugmentConfig(Config):
    """Training-time augmentation (Sec. "Supervision weighting and augmentation")."""

    rotation: Literal["none", "z", "so3"] = "z"
    """Random rotation of both clouds, the queries and the displacement targets: about z, full SO(3) or none."""
    max_angle_deg: float = 180.0
    """Rotation angle range for ``rotation: z`` is [-max_angle_deg, max_angle_deg]."""
    mask_patches: bool = True
    """Point-MAE-style masking of local patches of both clouds (partial observations)."""
    num_patches: int = 32
    """Patches per cloud (centres picked among the current cloud's points)."""
    mask_ratio: float = 0.3
    """Fraction of patches removed; removed points are replaced by copies of kept points (N fixed)."""
    mask_prob: float = 0.5
    """Probability that a sample is masked at all (the rest stay complete)."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.rotation in ("none", "z", "so3"), c, "rotation", self.rotation, "use none, z or so3")
        _check(0 <= self.max_angle_deg <= 180, c, "max_angle_deg", self.max_angle_deg, "use [0, 180]")
        _check(self.num_patches >= 1, c, "num_patches", self.num_patches, "use >= 1")
        _check(0 <= self.mask_ratio < 1, c, "mask_ratio", self.mask_ratio, "use [0, 1)")
        _check(0 <= self.mask_prob <= 1, c, "mask_prob", self.mask_prob, "use [0, 1]")


@dataclass(frozen=True, kw_only=True)
class LossConfig(Config):
    """Weights W of the flow-matching loss (Eq. 8)."""

    occluded_flow_weight: float = 0.1
    """Flow weight of queries not visible at t (query_visibility == 0); their contact weight stays 1."""
    magnitude_scale_m: float = 0.005
    """Flow weight is min(1 + |dy| / magnitude_scale_m, magnitude_cap), |dy| the true displacement (m)."""
    magnitude_cap: float = 3.0
    """Upper bound of the magnitude weight (1 disables it)."""
    contact_weight: float = 1.0
    """Weight of the contact channel relative to one flow channel."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(0 <= self.occluded_flow_weight <= 1, c, "occluded_flow_weight", self.occluded_flow_weight, "use [0, 1]")
        _check(self.magnitude_scale_m > 0, c, "magnitude_scale_m", self.magnitude_scale_m, "use a positive length (m)")
        _check(self.magnitude_cap >= 1, c, "magnitude_cap", self.magnitude_cap, "use >= 1")
        _check(self.contact_weight >= 0, c, "contact_weight", self.contact_weight, "use >= 0")


@dataclass(frozen=True, kw_only=True)
class OptimConfig(Config):
    """AdamW with linear warmup then cosine decay, and an EMA of the weights."""

    lr: float = 3e-4
    """Peak learning rate."""
    min_lr_ratio: float = 0.05
    """Final learning rate as a fraction of ``lr``."""
    weight_decay: float = 0.01
    """AdamW decoupled weight decay (not applied to norms, biases and embeddings)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    warmup_steps: int = 100
    """Linear warmup steps."""
    grad_clip: float = 1.0
    """Gradient-norm clip (0 disables)."""
    ema_decay: float = 0.999
    """EMA decay per step (the effective decay is min(ema_decay, (1 + step) / (10 + step)))."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.lr > 0, c, "lr", self.lr, "use a positive learning rate")
        _check(0 <= self.min_lr_ratio <= 1, c, "min_lr_ratio", self.min_lr_ratio, "use [0, 1]")
        _check(self.weight_decay >= 0, c, "weight_decay", self.weight_decay, "use >= 0")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), c, "betas", self.betas, "use two values in [0, 1)")
        _check(self.warmup_steps >= 0, c, "warmup_steps", self.warmup_steps, "use >= 0")
        _check(self.grad_clip >= 0, c, "grad_clip", self.grad_clip, "use >= 0 (0 disables)")
        _check(0 <= self.ema_decay < 1, c, "ema_decay", self.ema_decay, "use [0, 1)")


def read_yaml_mapping(path: Path, *, fields_of: str, not_found: str) -> dict:
    """The top-level mapping of a training YAML file (the generator's or a baseline's preset).

    Raises :class:`ConfigError` naming ``path``: ``not_found`` when it does not exist, the parser's message when it
    is not YAML, and that it must map ``fields_of`` fields when its top level is not a mapping."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: {not_found}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of {fields_of} fields at the top level")
    return data


@dataclass(frozen=True, kw_only=True)
class TrainConfig(Config):
    """One training run of the contact-flow generator: ``train(cfg)`` reads ``dataset`` and writes ``runs/NAME``."""

    dataset: str = ""
    """Root folder of a flowkit LeRobot v3.0 contact-flow dataset."""
    repo_id: str = ""
    """LeRobot repo id of the dataset (default: the dataset folder's name); only used for bookkeeping."""
    name: str = "surgflow"
    """Run name: outputs go to ``output_dir/name``."""
    output_dir: str = "runs"
    """Folder holding the runs."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Architecture of the generator."""
    data: DataConfig = field(default_factory=DataConfig)
    """Train/validation split."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Augmentation."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights (Eq. 8)."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimizer, schedule and EMA."""
    steps: int = 20000
    """Total optimizer steps (the cosine schedule spans them)."""
    batch_size: int = 32
    """Samples per step (per process under DDP)."""
    eval_every: int = 500
    """Validate (EMA weights) every this many steps and at the end."""
    checkpoint_every: int = 1000
    """Write a checkpoint every this many steps and at the end."""
    keep_checkpoints: int = 3
    """Keep the newest this many step folders (0 keeps all)."""
    best_metric: str = "ade_mm"
    """Validation metric that selects ``checkpoints/best/`` (EMA weights of the best evaluation so far):
    ``ade_mm``, ``fde_mm``, ``grasp_error_median_mm``, ``grasp_error_mm``, ``val_loss`` (lower is better) or
    ``contact_f1`` (higher); empty keeps no best checkpoint."""
    log_every: int = 10
    """Append the training loss to metrics.csv every this many steps."""
    eval_euler_steps: int = 10
    """Euler steps of the sampler during validation."""
    eval_samples: int = 4
    """Samples drawn per validation frame (z_t computed once). ADE/FDE, contact F1 and the grasp-point error
    score their mean, the point estimate; ``sample_ade_mm``/``sample_fde_mm`` score the first sample alone
    (what a controller acting on one sample sees). One sample of a well-calibrated generator is further
    from the truth than the mean wherever the future is uncertain."""
    seed: int = 0
    """Seeds initialization, data order, augmentation, noise and tau; runs are reproducible on the CPU."""
    device: str = "auto"
    """``auto`` (cuda if available), ``cpu``, ``cuda`` or ``cuda:N``; under DDP each rank uses cuda:LOCAL_RANK."""
    resume: bool = False
    """Continue ``output_dir/name`` from its latest checkpoint (same step, lr and data order)."""
    overwrite: bool = False
    """Delete an existing run folder of the same name instead of refusing to start."""
    progress: bool = True
    """Show a rich progress bar with the loss."""
    rerun: bool = False
    """Also log the metrics as rerun scalars to ``output_dir/name/metrics.rrd``."""
    num_threads: int = 0
    """torch CPU threads (0 leaves torch's default)."""
    stop_after_steps: int = 0
    """Stop (with a checkpoint) after this many steps in this process, e.g. for time-limited cluster jobs;
    0 runs to ``steps``. The schedule still spans ``steps``; ``resume: true`` continues."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(bool(self.name) and "/" not in self.name, c, "name", self.name, "use a non-empty name without '/'")
        for f in ("steps", "batch_size", "eval_every", "checkpoint_every", "log_every", "eval_euler_steps",
                  "eval_samples"):
            _check(getattr(self, f) >= 1, c, f, getattr(self, f), "use a positive integer")
        _check(self.keep_checkpoints >= 0, c, "keep_checkpoints", self.keep_checkpoints, "use >= 0 (0 keeps all)")
        _check(self.best_metric in BEST_METRICS, c, "best_metric", self.best_metric,
               f"use one of {sorted(BEST_METRICS)}")
        _check(self.num_threads >= 0, c, "num_threads", self.num_threads, "use >= 0")
        _check(self.stop_after_steps >= 0, c, "stop_after_steps", self.stop_after_steps, "use >= 0 (0: run to steps)")
        _check(
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda") or self.device == "mps",
            c, "device", self.device, "use auto, cpu, cuda or cuda:N",
        )
        if self.resume and self.overwrite:
            raise ConfigError(f"{c}: resume and overwrite are both set; pick one (resume keeps the run, overwrite deletes it)")
        _check(math.isfinite(self.optim.lr), c, "optim.lr", self.optim.lr, "use a finite learning rate")

    @property
    def run_dir(self) -> Path:
        """``output_dir/name``."""
        return Path(self.output_dir) / self.name

    def setup(self):
        """Run this config: ``train(self)`` -> :class:`flowkit.train.trainer.TrainResult`."""
        from flowkit.train.trainer import train

        return train(self)

    def to_yaml(self) -> str:
        """The resolved config as YAML (what ``config.yaml`` holds)."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides: object) -> TrainConfig:
        """Load a YAML preset/config file, then apply top-level ``overrides`` (e.g. ``dataset=...``)."""
        path = Path(path)
        data = read_yaml_mapping(path, fields_of="TrainConfig",
                                 not_found=f"config file not found; presets: {available_presets()}")
        data.update({k: v for k, v in overrides.items()})
        return cls.from_dict(data, where=str(path))


def available_presets() -> list[str]:
    """Names of the presets in ``pipelines/train/`` (``cpu_small``, ``paper``, ...)."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def preset_path(name_or_path: str | Path) -> Path:
    """A training preset's YAML: ``name_or_path`` itself when it is a YAML path or exists, else
    ``pipelines/train/NAME.yaml`` (which may not exist)."""
    p = Path(name_or_path)
    return p if (p.suffix in (".yaml", ".yml") or p.exists()) else PRESETS_DIR / f"{name_or_path}.yaml"


def load_preset(name_or_path: str | Path, **overrides: object) -> TrainConfig:
    """A preset by name (``cpu_small``) or a YAML file path, with top-level ``overrides`` applied."""
    path = preset_path(name_or_path)
    if path != Path(name_or_path) and not path.is_file():
        raise ConfigError(f"unknown training preset {str(name_or_path)!r}; known presets: {available_presets()} "
                          f"(in {PRESETS_DIR}) or pass a YAML file")
    return TrainConfig.from_yaml(path, **overrides)
