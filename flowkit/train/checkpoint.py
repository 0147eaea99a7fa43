"""Training checkpoints: ``runs/NAME/checkpoints/step_XXXXXX/`` plus an atomically written ``latest``.

A step folder is written under a temporary name and renamed when complete, then ``latest`` is replaced
(write to a temp file, ``os.replace``): a kill at any moment leaves either the previous or the new
checkpoint as ``latest``, never a partial one. Besides the model files of :mod:`flowkit.model.checkpoint`
it holds ``training_state.pt`` (step, optimizer, scheduler, torch RNG) for an exact resume.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file

from flowkit.errors import InputError
from flowkit.model.checkpoint import CHECKPOINTS_DIR, EMA_FILE, LATEST_FILE, MODEL_FILE, write_model_files
from flowkit.model.generator import ContactFlowGenerator

STATE_FILE = "training_state.pt"
BEST_DIR = "best"  # checkpoints/best/: EMA model files of the best validation so far (no training state)
BEST_INFO = "best.json"
HIGHER_IS_BETTER = frozenset({"contact_f1"})


def step_dir_name(step: int) -> str:
    """``step_000100``."""
    return f"step_{step:06d}"


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file and ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(
    run_dir: Path,
    step: int,
    *,
    model: ContactFlowGenerator,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    config_yaml: str,
    keep: int = 0,
) -> Path:
    """Write the checkpoint of ``step`` (normalization from ``model``) and point ``latest`` at it; prune to the newest ``keep`` (0: all)."""
    ckdir = run_dir / CHECKPOINTS_DIR
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / step_dir_name(step)
    tmp = ckdir / f".tmp_{final.name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    write_model_files(tmp, model, ema=ema, config_yaml=config_yaml)
    torch.save(
        {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "torch_rng": torch.get_rng_state(),
        },
        tmp / STATE_FILE,
    )
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    write_text_atomic(ckdir / LATEST_FILE, final.name + "\n")
    if keep > 0:
        steps = sorted(p for p in ckdir.glob("step_*") if p.is_dir())
        for old in steps[:-keep]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
    return final


def best_checkpoint_info(run_dir: Path) -> dict | None:
    """``checkpoints/best/best.json`` (``step``, ``metric``, ``value``), or None when there is no best yet."""
    info = Path(run_dir) / CHECKPOINTS_DIR / BEST_DIR / BEST_INFO
    if not info.is_file():
        return None
    return json.loads(info.read_text())


def is_better(metric: str, value: float, best: float | None) -> bool:
    """Whether validation ``metric`` = ``value`` beats ``best`` (None: nothing yet; NaN never wins)."""
    if not math.isfinite(value):
        return False
    if best is None or not math.isfinite(best):
        return True
    return value > best if metric in HIGHER_IS_BETTER else value < best


def save_best(run_dir: Path, step: int, *, metric: str, value: float, ema: ContactFlowGenerator,
              config_yaml: str) -> Path:
    """Write the EMA weights of ``step`` as ``checkpoints/best/`` (a folder :func:`flowkit.model.Predictor.
    from_checkpoint` loads) with ``best.json``; written under a temporary name, then swapped in."""
    ckdir = Path(run_dir) / CHECKPOINTS_DIR
    ckdir.mkdir(parents=True, exist_ok=True)
    final, tmp, old = ckdir / BEST_DIR, ckdir / f".tmp_{BEST_DIR}", ckdir / f".old_{BEST_DIR}"
    for p in (tmp, old):
        if p.exists():
            shutil.rmtree(p)
    write_model_files(tmp, ema, ema=ema, config_yaml=config_yaml)
    (tmp / BEST_INFO).write_text(json.dumps({"step": step, "metric": metric, "value": value}) + "\n")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The step folder ``latest`` names, or None when the run has no complete checkpoint."""
    latest = run_dir / CHECKPOINTS_DIR / LATEST_FILE
    if not latest.is_file():
        return None
    step_dir = latest.parent / latest.read_text().strip()
    if not (step_dir / STATE_FILE).is_file():
        raise InputError(f"{latest}: names {step_dir.name}, which is incomplete; delete {latest} to start over "
                         "or point it at an older step folder")
    return step_dir


def load_checkpoint(
    step_dir: Path,
    *,
    model: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> int:
    """Restore weights, EMA, optimizer, scheduler and the torch RNG from ``step_dir``; returns the step."""
    model.load_state_dict(load_file(str(step_dir / MODEL_FILE)))
    ema.load_state_dict(load_file(str(step_dir / EMA_FILE)))
    state = torch.load(step_dir / STATE_FILE, map_location="cpu", weights_only=True)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"])
