"""Shared plumbing for the learned-model stage plugins (``masks: sam2``, ``disparity: raft``, ``tracks2d: raft``).

Every learned model is a plugin loaded from a local checkpoint: nothing is downloaded at run time. This module
owns what they have in common:

- :func:`resolve_device`: ``auto`` picks CUDA when torch sees a GPU, else the CPU; ``cuda`` without a GPU is
  refused with the fix instead of failing deep inside torch.
- :func:`checkpoint_path`: the configured checkpoint exists and is a file, else a
  :class:`~flowkit.errors.PluginUnavailableError` naming the config field, the path and where to get weights.
- :func:`load_state_dict`: ``torch.load(weights_only=True)`` of a plain state dict or one nested under a key
  (``model``, ``state_dict``), with an error that names the file when it is not a checkpoint.
- :func:`checkpoint_files`: the files a plugin reads, for :meth:`flowkit.etl.stage.Stage.external_files`, so
  the runner puts their sha256 into the stage's cache key (a new checkpoint recomputes the stage).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flowkit.errors import ConfigError, PluginUnavailableError

DEVICES = ("auto", "cpu", "cuda")


def check_device_name(owner: str, device: str) -> None:
    """Config-time check of a ``device`` field: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``."""
    if device in DEVICES or (device.startswith("cuda:") and device[5:].isdigit()):
        return
    raise ConfigError(f"{owner}.device must be one of auto, cpu, cuda, cuda:N; got {device!r}")


def resolve_device(device: str, stage: str) -> str:
    """The torch device to run on: ``auto`` -> ``cuda`` when available, else ``cpu``; an explicit CUDA device
    without a GPU is refused (:class:`PluginUnavailableError`) with the fix."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PluginUnavailableError(
            f"{stage}.device = {device!r} but torch sees no CUDA GPU on this machine; "
            f"use --set {stage}.device=cpu (or auto)")
    if device.startswith("cuda:") and int(device[5:]) >= torch.cuda.device_count():
        raise PluginUnavailableError(
            f"{stage}.device = {device!r} but torch sees {torch.cuda.device_count()} CUDA GPU(s) (cuda:0.."
            f"cuda:{torch.cuda.device_count() - 1}); use --set {stage}.device=cuda:0 (or auto)")
    return device


def checkpoint_path(stage: str, impl: str, checkpoint: str, where: str, field: str = "checkpoint",
                    alternative: str = "") -> Path:
    """The configured checkpoint as an existing file, else :class:`PluginUnavailableError` naming
    ``<stage>.<field>``, the path, ``where`` (how to get the official weights) and ``alternative`` (the
    classical impl to use instead)."""
    alt = f"; or use {alternative}" if alternative else ""
    if not checkpoint:
        raise PluginUnavailableError(
            f"{stage}: {impl} needs a local checkpoint ({stage}.{field} is empty); {where}, then "
            f"--set {stage}.{field}=/path/to/file{alt}")
    p = Path(checkpoint).expanduser()
    if not p.is_file():
        raise PluginUnavailableError(
            f"{stage}: {impl} checkpoint {str(p)!r} not found ({stage}.{field}); {where}, then "
            f"--set {stage}.{field}=/path/to/file{alt}")
    return p


def load_state_dict(path: Path, stage: str, keys: tuple[str, ...] = ("model", "state_dict")) -> dict[str, Any]:
    """The tensors of a checkpoint file: a plain state dict, or one nested under one of ``keys``.

    Loaded with ``weights_only=True`` (no pickled code runs) onto the CPU; the caller moves the model.
    """
    import torch

    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a file that is not a checkpoint
        raise PluginUnavailableError(
            f"{stage}: {path} is not a torch checkpoint torch.load can read ({type(e).__name__}: {e}); "
            "give the .pt/.pth file of the model's weights") from None
    if isinstance(obj, Mapping):
        for k in keys:
            if k in obj and isinstance(obj[k], Mapping):
                obj = obj[k]
                break
    if not isinstance(obj, Mapping) or not obj or not all(hasattr(v, "shape") for v in obj.values()):
        raise PluginUnavailableError(
            f"{stage}: {path} holds no state dict of tensors (top-level keys: "
            f"{list(obj)[:6] if isinstance(obj, Mapping) else type(obj).__name__}); give the model's weights file")
    return dict(obj)


def load_into(model: Any, state: Mapping[str, Any], path: Path, stage: str, model_name: str,
              field: str = "model") -> None:
    """``model.load_state_dict(state, strict=True)``, refusing a checkpoint of another architecture with the
    missing and unexpected keys and the config field (``<stage>.<field>``) to change."""
    result = None
    try:
        result = model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0:4]
        raise PluginUnavailableError(
            f"{stage}: {path} does not fit the {model_name} model ({' '.join(first)}); the checkpoint is of "
            f"another architecture: set {stage}.{field} to the one it was trained for") from None
    del result


def checkpoint_files(*paths: str) -> list[Path]:
    """The non-empty paths among ``paths``, for a stage's ``external_files`` (their sha256 enters the cache key)."""
    return [Path(p).expanduser() for p in paths if p]
