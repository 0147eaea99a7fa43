"""Read a flowkit dataset back through LeRobot: the dataset object and one episode's arrays."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.dataset import backend


def load_dataset(root: str | Path, *, video_backend: str | None = None, **kwargs: Any) -> Any:
    """``LeRobotDataset`` at ``root`` with a video backend that works here (pyav unless torchcodec
    decodes); ``kwargs`` go to LeRobot (``delta_timestamps``, ``episodes``, ...)."""
    return backend.open_dataset(root, video_backend=video_backend, **kwargs)


def episode_bounds(dataset: Any, episode_index: int) -> tuple[int, int]:
    """Global frame range ``[from, to)`` of an episode."""
    ep = dataset.meta.episodes[int(episode_index)]
    return int(ep["dataset_from_index"]), int(ep["dataset_to_index"])


def episode_arrays(
    dataset: Any, episode_index: int, columns: Iterable[str] | None = None
) -> dict[str, np.ndarray]:
    """The parquet (non-video) columns of one episode as (T, ...) numpy arrays, without decoding video.

    ``dataset`` must be loaded with all episodes (the default), so row i of its table is frame index i.
    """
    start, stop = episode_bounds(dataset, episode_index)
    table = dataset.hf_dataset
    cols = list(table.column_names if columns is None else columns)
    rows = table.with_format("numpy", columns=cols)[start:stop]
    return {c: np.asarray(rows[c]) for c in cols}
