"""Reading and writing the model part of a checkpoint folder.

A checkpoint folder (``runs/NAME/checkpoints/step_XXXXXX/``) holds ``model.safetensors`` (raw weights),
``ema.safetensors`` (EMA weights, what inference uses by default), ``normalization.json`` and
``config.yaml`` (the resolved training config; its ``model:`` section is the :class:`ModelConfig`).
The training-only state (optimizer, scheduler, RNG) is written by :mod:`flowkit.train.checkpoint`.
"""

from __future__ import annotations

from pathlib import Path

import torch
import yaml
from safetensors.torch import load_file, save_file

from flowkit.errors import ConfigError, InputError
from flowkit.model.config import LEGACY_MODEL_FIELDS, ModelConfig
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.normalization import Normalization

MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
NORMALIZATION_FILE = "normalization.json"
CONFIG_FILE = "config.yaml"
CHECKPOINTS_DIR = "checkpoints"
LATEST_FILE = "latest"  # text file in checkpoints/ naming the newest complete step folder


def state_dict_cpu(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Contiguous CPU copies of ``module``'s persistent tensors (safetensors needs contiguous, unshared)."""
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in module.state_dict().items()}


def save_weights(path: Path, module: torch.nn.Module) -> None:
    """Write ``module``'s state dict as safetensors."""
    save_file(state_dict_cpu(module), str(path))


def write_model_files(
    folder: Path, model: ContactFlowGenerator, *, ema: torch.nn.Module | None = None, config_yaml: str | None = None
) -> None:
    """Write the inference part of a checkpoint into ``folder``: weights, EMA weights (``model``'s when
    ``ema`` is None), ``normalization.json`` and ``config.yaml`` (default: ``model: <ModelConfig>``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_weights(folder / MODEL_FILE, model)
    save_weights(folder / EMA_FILE, ema if ema is not None else model)
    model.normalization.to_json(folder / NORMALIZATION_FILE)
    if config_yaml is None:
        config_yaml = yaml.safe_dump({"model": model.cfg.to_dict()}, sort_keys=False)
    (folder / CONFIG_FILE).write_text(config_yaml)


def resolve_checkpoint(path: str | Path) -> Path:
    """The checkpoint folder meant by ``path``: a step folder, a ``checkpoints/`` folder or a run folder.

    For the latter two the ``latest`` pointer is followed. Raises :class:`InputError` naming the fix.
    """
    p = Path(path)
    if (p / MODEL_FILE).is_file():
        return p
    for ckdir in (p, p / CHECKPOINTS_DIR):
        latest = ckdir / LATEST_FILE
        if latest.is_file():
            step_dir = ckdir / latest.read_text().strip()
            if (step_dir / MODEL_FILE).is_file():
                return step_dir
            raise InputError(f"{latest}: points to {step_dir.name}, which has no {MODEL_FILE}; "
                             "the checkpoint is incomplete, point at an older step folder instead")
    raise InputError(
        f"{p}: not a checkpoint: expected {MODEL_FILE} in it, or {CHECKPOINTS_DIR}/{LATEST_FILE} under it "
        "(pass a run folder runs/NAME or a step folder runs/NAME/checkpoints/step_XXXXXX)"
    )


def read_model_config(ckpt: Path) -> ModelConfig:
    """The :class:`ModelConfig` in ``ckpt/config.yaml`` (its ``model:`` section); fields the file lacks
    (written before they existed) take :data:`~flowkit.model.config.LEGACY_MODEL_FIELDS`, the behaviour
    the checkpoint was trained with."""
    path = ckpt / CONFIG_FILE
    if not path.is_file():
        raise InputError(f"{path}: missing; a checkpoint folder must contain the resolved config")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({exc})") from exc
    section = data.get("model", data) if isinstance(data, dict) else None
    if isinstance(section, dict):
        # Fields added later default to the behaviour the checkpoint was trained with, not today's default.
        section = {**LEGACY_MODEL_FIELDS, **section}
    try:
        return ModelConfig.from_dict(section, where=f"{path}: model")
    except ConfigError as exc:
        raise InputError(str(exc)) from exc


def load_generator(path: str | Path, *, use_ema: bool = True, device: str | torch.device = "cpu") -> ContactFlowGenerator:
    """Build the generator of a checkpoint with its weights (EMA by default) and normalization, in eval mode."""
    ckpt = resolve_checkpoint(path)
    cfg = read_model_config(ckpt)
    norm = Normalization.from_json(ckpt / NORMALIZATION_FILE)
    model = ContactFlowGenerator(cfg, norm)
    wfile = ckpt / (EMA_FILE if use_ema and (ckpt / EMA_FILE).is_file() else MODEL_FILE)
    try:
        state = load_file(str(wfile))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise InputError(f"{wfile}: cannot read weights ({exc}); the file is corrupt, use another checkpoint") from exc
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        missing, unexpected = [str(exc).splitlines()[-1].strip()], []
    if missing or unexpected:
        raise InputError(
            f"{wfile}: weights do not match {ckpt / CONFIG_FILE} (missing {missing[:3]}, unexpected "
            f"{unexpected[:3]}); the config and weights come from different runs"
        )
    return model.to(device).eval()
