"""Evaluation seeds disjoint from training seeds.

A checkpoint written by ``flowkit train`` records its dataset (``config.yaml: dataset``); the dataset records the
source recording of every episode (``meta/flowkit/episode_*.json: source``), named ``<task>_<robot>_<seed>`` by
``flowkit sim record``. :func:`training_seeds` reads them back; :func:`check_disjoint` refuses an evaluation whose
seeds of a task overlap the seeds a checkpoint was trained on for that task.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from flowkit.errors import InputError

_SOURCE = re.compile(r"^(?P<task>[a-z_]+?)_(?P<robot>[a-z0-9]+)_(?P<seed>\d+)$")


@dataclass
class TrainingSeeds:
    """What a checkpoint says about the seeds it was trained on."""

    checkpoint: str
    dataset: str | None = None
    seeds: dict[str, set[int]] = field(default_factory=dict)
    """task -> seeds of its recordings."""
    note: str = ""
    """Why the seeds are unknown ('' when they were read)."""

    def record(self) -> dict:
        """JSON-ready summary (seed ranges per task)."""
        return {"checkpoint": self.checkpoint, "dataset": self.dataset, "note": self.note,
                "seeds": {t: [min(s), max(s), len(s)] for t, s in sorted(self.seeds.items()) if s}}


def training_seeds(checkpoint: str | Path) -> TrainingSeeds:
    """The training seeds of ``checkpoint`` per task, read through its dataset (module docstring); a missing
    config, dataset or source name leaves them unknown, with the reason in ``note``."""
    import yaml

    from flowkit.dataset.meta import read_episode_metas
    from flowkit.model.checkpoint import CONFIG_FILE, resolve_checkpoint
    from flowkit.train import dp3, idm

    if (Path(checkpoint) / dp3.CHECKPOINT_FILE).is_file():  # a DP3 run folder: dp3.yaml records the dataset
        ckpt, cfg_file = Path(checkpoint), Path(checkpoint) / dp3.CONFIG_FILE
    elif (Path(checkpoint) / idm.CHECKPOINT_FILE).is_file():  # an IDM run folder: idm.yaml records the dataset
        ckpt, cfg_file = Path(checkpoint), Path(checkpoint) / idm.CONFIG_FILE
    else:
        ckpt = resolve_checkpoint(checkpoint)
        cfg_file = ckpt / CONFIG_FILE
    out = TrainingSeeds(checkpoint=str(ckpt))
    try:
        cfg = yaml.safe_load(cfg_file.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        out.note = f"{cfg_file} unreadable ({exc})"
        return out
    ds = cfg.get("dataset") if isinstance(cfg, dict) else None
    if not ds:
        out.note = f"{cfg_file} records no dataset"
        return out
    out.dataset = str(ds)
    metas = read_episode_metas(ds)
    if not metas:
        out.note = f"dataset {ds} not found or without meta/flowkit/episode_*.json"
        return out
    unnamed = 0
    for meta in metas.values():
        m = _SOURCE.match(str(meta.get("source", "")))
        if m is None:
            unnamed += 1
            continue
        out.seeds.setdefault(m["task"], set()).add(int(m["seed"]))
    if unnamed:
        out.note = f"{unnamed} episode(s) of {ds} have no <task>_<robot>_<seed> source name"
    return out


def check_disjoint(task: str, eval_seeds: list[int], trained: TrainingSeeds) -> None:
    """Raise :class:`InputError` when an evaluation seed of ``task`` is a training seed of ``trained``."""
    overlap = sorted(set(eval_seeds) & trained.seeds.get(task, set()))
    if overlap:
        top = max(trained.seeds[task])
        raise InputError(f"{trained.checkpoint}: trained on {trained.dataset}, whose {task} recordings include "
                         f"evaluation seed(s) {overlap[:5]}{' ...' if len(overlap) > 5 else ''}; evaluate on unseen "
                         f"seeds, e.g. --seed {top + 1}")
