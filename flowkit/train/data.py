"""Training samples from a flowkit LeRobot v3.0 contact-flow dataset.

The dataset is opened with ``LeRobotDataset(repo_id, root=ds, delta_timestamps={POINTCLOUD: [-1/fps, 0]})``
so lerobot defines which frame is P_{t-1} (at an episode's first frame it repeats the first frame). The
non-image columns the trainer needs are then read once into memory as numpy arrays
(:class:`FrameTable`) and batches are gathered by index: images and videos are never decoded.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from flowkit.dataset import keys
from flowkit.errors import InputError

log = logging.getLogger(__name__)

REQUIRED_FEATURES: tuple[str, ...] = (
    keys.POINTCLOUD,
    keys.POINTCLOUD_COUNT,
    keys.QUERIES,
    keys.QUERY_VISIBILITY,
    keys.CONTACT_FLOW,
    keys.CONTACT_FLOW_VALID,
)


# Written by datasets from this version on; older datasets load with the behaviour they were made for
# (every query known, contact supervised exactly where the displacement is).
OPTIONAL_FEATURES: tuple[str, ...] = (keys.QUERY_KNOWN, keys.CONTACT_VALID)


@dataclass
class Batch:
    """A batch of training samples (torch tensors), every 3D quantity in metres in the object frame.

    Attributes:
        cloud_prev: (B, N, 3) P_{t-1}.  cloud_now: (B, N, 3) P_t.  queries: (B, K, 3) Q_t (hidden
        queries at their last known position).  visibility: (B, K) v_t in {0, 1}.
        target: (B, K, H, 4) contact flow (displacement m, contact).
        valid: (B, K, H) contact_flow_valid (displacement).  sample_valid: (B,) 0 for frames to ignore.
        contact_valid: (B, K, H) contact_flow_contact_valid (contact channel).
        query_known: (B, K) 1 where Q_t holds a position of the query (0: never seen so far).
        real_prev, real_now: (B, N) bool, rows that are real points (not padding, not patch-mask refills).
    """

    cloud_prev: torch.Tensor
    cloud_now: torch.Tensor
    queries: torch.Tensor
    visibility: torch.Tensor
    target: torch.Tensor
    valid: torch.Tensor
    sample_valid: torch.Tensor
    # None (a batch built by hand): contact supervised where ``valid`` is, every query known, every row real.
    contact_valid: torch.Tensor | None = None
    query_known: torch.Tensor | None = None
    real_prev: torch.Tensor | None = None
    real_now: torch.Tensor | None = None

    @property
    def contact_weight_mask(self) -> torch.Tensor:
        """(B, K, H) where the contact channel is supervised: ``contact_valid``, else ``valid``."""
        return self.valid if self.contact_valid is None else self.contact_valid

    def model_inputs(self) -> dict[str, torch.Tensor]:
        """The optional per-sample inputs of :meth:`ContactFlowGenerator.encode` this batch holds."""
        out = {"real_prev": self.real_prev, "real_now": self.real_now,
               "query_visible": self.visibility, "query_known": self.query_known}
        return {k: v for k, v in out.items() if v is not None}

    def to(self, device: torch.device | str) -> Batch:
        """The batch on ``device``."""
        return Batch(**{k: None if v is None else v.to(device) for k, v in self.__dict__.items()})

    def replace(self, **changes: torch.Tensor) -> Batch:
        """A copy with some tensors replaced."""
        return Batch(**{**self.__dict__, **changes})


@dataclass
class FrameTable:
    """The dataset's per-frame arrays in memory (row r = loaded frame r).

    ``prev_row[r]`` is the row of P_{t-1} as lerobot's ``delta_timestamps`` define it.
    """

    cloud: np.ndarray  # (F, N, 3) float32
    count: np.ndarray  # (F,) int64
    queries: np.ndarray  # (F, K, 3)
    visibility: np.ndarray  # (F, K)
    target: np.ndarray  # (F, K, H, 4)
    valid: np.ndarray  # (F, K, H)
    episode: np.ndarray  # (F,) int64 episode_index
    prev_row: np.ndarray  # (F,) int64
    fps: float
    root: Path
    known: np.ndarray | None = None  # (F, K) query_known; None (older datasets): every query known
    contact_valid: np.ndarray | None = None  # (F, K, H); None (older datasets): equal to valid

    def __len__(self) -> int:
        return int(self.cloud.shape[0])

    @property
    def num_queries(self) -> int:
        return int(self.queries.shape[1])

    @property
    def horizon(self) -> int:
        return int(self.target.shape[2])

    def batch(self, rows: np.ndarray, *, min_cloud_points: int = 1) -> Batch:
        """Gather ``rows`` into a :class:`Batch` (non-finite targets are marked invalid and zeroed)."""
        rows = np.asarray(rows, dtype=np.int64)
        target = self.target[rows]
        finite = np.isfinite(target).all(-1)
        valid = self.valid[rows] * finite
        contact_valid = (self.valid if self.contact_valid is None else self.contact_valid)[rows] * finite
        known = np.ones_like(self.visibility[rows]) if self.known is None else self.known[rows]
        target = np.where(finite[..., None], target, 0.0).astype(np.float32)
        sample_valid = (self.count[rows] >= min_cloud_points).astype(np.float32)
        n = self.cloud.shape[1]
        prev = self.prev_row[rows]
        t = torch.from_numpy
        return Batch(
            cloud_prev=t(self.cloud[prev]),
            cloud_now=t(self.cloud[rows]),
            queries=t(self.queries[rows]),
            visibility=t(self.visibility[rows].astype(np.float32)),
            target=t(target),
            valid=t(valid.astype(np.float32)),
            sample_valid=t(sample_valid),
            contact_valid=t(contact_valid.astype(np.float32)),
            query_known=t(known.astype(np.float32)),
            real_prev=t(np.arange(n)[None, :] < self.count[prev][:, None]),
            real_now=t(np.arange(n)[None, :] < self.count[rows][:, None]),
        )


def open_lerobot(root: str | Path, repo_id: str = ""):
    """``LeRobotDataset(repo_id, root, delta_timestamps={POINTCLOUD: [-1/fps, 0]})`` with checked features.

    Raises :class:`InputError` naming the file and the missing feature when the dataset is not a flowkit
    contact-flow dataset.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from flowkit.dataset.meta import check_lerobot_meta

    root = Path(root)
    info = root / "meta" / "info.json"
    if not info.is_file():
        raise InputError(f"{root}: not a LeRobot dataset ({info} missing); pass the dataset root folder")
    check_lerobot_meta(root)
    repo_id = repo_id or root.name
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    missing = [k for k in REQUIRED_FEATURES if k not in meta.features]
    if missing:
        raise InputError(
            f"{info}: features {missing} missing; training needs {list(REQUIRED_FEATURES)}. "
            "Re-export the dataset with flowkit's dataset writer (it writes contact_flow and its masks)"
        )
    fps = float(meta.fps)
    from flowkit.dataset.backend import local_lerobot

    with local_lerobot():  # offline, and the HF datasets cache in a temporary folder, not the user's home
        return LeRobotDataset(repo_id, root=root, delta_timestamps={keys.POINTCLOUD: [-1.0 / fps, 0.0]})


def _check_shapes(arrays: dict[str, np.ndarray], info: Path) -> None:
    f = arrays[keys.POINTCLOUD].shape[0]
    cloud, q, flow = arrays[keys.POINTCLOUD], arrays[keys.QUERIES], arrays[keys.CONTACT_FLOW]
    if cloud.ndim != 3 or cloud.shape[2] != 3:
        raise InputError(f"{info}: {keys.POINTCLOUD} must be (N, 3) per frame, got {cloud.shape[1:]}")
    if q.ndim != 3 or q.shape[2] != 3:
        raise InputError(f"{info}: {keys.QUERIES} must be (K, 3) per frame, got {q.shape[1:]}")
    k = q.shape[1]
    if flow.ndim != 4 or flow.shape[1] != k or flow.shape[3] != 4:
        raise InputError(f"{info}: {keys.CONTACT_FLOW} must be (K={k}, H, 4) per frame, got {flow.shape[1:]}")
    expect = {keys.QUERY_VISIBILITY: (f, k), keys.CONTACT_FLOW_VALID: (f, k, flow.shape[2])}
    for key, shape in expect.items():
        if arrays[key].shape != shape:
            raise InputError(f"{info}: {key} must be {shape[1:]} per frame, got {arrays[key].shape[1:]}")


def load_frame_table(root: str | Path, repo_id: str = "", *, dataset=None) -> FrameTable:
    """Open the dataset through lerobot and read the training columns into a :class:`FrameTable`; ``dataset``: the
    :func:`open_lerobot` of ``root`` when the caller already holds it (it reads more columns of the same rows)."""
    ds = open_lerobot(root, repo_id) if dataset is None else dataset
    optional = [k for k in OPTIONAL_FEATURES if k in ds.meta.features]
    cols = [*REQUIRED_FEATURES, *optional, "index", "episode_index"]
    arrays = ds.hf_dataset.select_columns(cols).with_format("numpy")[:]
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    info = Path(root) / "meta" / "info.json"
    if arrays[keys.POINTCLOUD].shape[0] == 0:
        raise InputError(f"{root}: the dataset has no frames; record or export at least one episode")
    _check_shapes(arrays, info)
    count = arrays[keys.POINTCLOUD_COUNT].reshape(-1).astype(np.int64)

    # P_{t-1}: lerobot's delta indices, clamped to the episode exactly as LeRobotDataset.__getitem__ does.
    delta = int(ds.delta_indices[keys.POINTCLOUD][0])
    index = arrays["index"].astype(np.int64)
    episode = arrays["episode_index"].astype(np.int64)
    ep_from = np.array([ds.meta.episodes[int(e)]["dataset_from_index"] for e in episode], dtype=np.int64)
    ep_to = np.array([ds.meta.episodes[int(e)]["dataset_to_index"] for e in episode], dtype=np.int64)
    prev_abs = np.clip(index + delta, ep_from, ep_to - 1)
    order = np.argsort(index)
    prev_row = order[np.searchsorted(index[order], prev_abs)]
    return FrameTable(
        cloud=arrays[keys.POINTCLOUD].astype(np.float32),
        count=count,
        queries=arrays[keys.QUERIES].astype(np.float32),
        visibility=arrays[keys.QUERY_VISIBILITY].astype(np.float32),
        target=arrays[keys.CONTACT_FLOW].astype(np.float32),
        valid=arrays[keys.CONTACT_FLOW_VALID].astype(np.float32),
        episode=episode,
        prev_row=prev_row.astype(np.int64),
        fps=float(ds.fps),
        root=Path(root),
        known=arrays[keys.QUERY_KNOWN].astype(np.float32) if keys.QUERY_KNOWN in arrays else None,
        contact_valid=arrays[keys.CONTACT_VALID].astype(np.float32) if keys.CONTACT_VALID in arrays else None,
    )


@dataclass(frozen=True)
class Split:
    """Episode-level split: frame rows of each side and the episodes they come from."""

    train_rows: np.ndarray
    val_rows: np.ndarray
    train_episodes: tuple[int, ...]
    val_episodes: tuple[int, ...]


def split_episodes(table: FrameTable, val_fraction: float, seed: int, *, min_cloud_points: int = 1) -> Split:
    """Hold out whole episodes, per task: of each task's E episodes, ``round(val_fraction * E)`` (at least
    1 when E >= 2 and val_fraction > 0, at most E - 1).

    Stratified so that a multi-task dataset (``flowkit dataset merge``) holds out, for every task, exactly
    the episodes a single-task dataset of that task holds out with the same ``seed``: each task's
    episodes, in their order, are shuffled by a fresh ``np.random.default_rng(seed)`` (the draw depends
    only on their number), so a single-task dataset's split is the one it always had. The task of an
    episode is ``meta/flowkit/episode_*.json: task`` under ``table.root``; a table without those files
    (or with an episode lacking its task) is split as one task. Frames with fewer than
    ``min_cloud_points`` real cloud points are dropped from both sides.
    """
    eps = np.unique(table.episode)
    by_task: dict[str, list[int]] = {}
    for e, task in zip(eps.tolist(), _episode_tasks(table.root, eps), strict=True):
        by_task.setdefault(task, []).append(int(e))
    val_list: list[int] = []
    for task, task_eps in by_task.items():
        perm = np.random.default_rng(seed).permutation(np.asarray(task_eps, dtype=np.int64))
        n_val = 0
        if val_fraction > 0 and len(task_eps) >= 2:
            n_val = min(len(task_eps) - 1, max(1, round(val_fraction * len(task_eps))))
        elif val_fraction > 0 and len(by_task) > 1:
            log.warning("%s: task %r has only %d episode(s); none of it is held out", table.root, task,
                        len(task_eps))
        val_list += perm[:n_val].tolist()
    val_eps = np.sort(np.asarray(val_list, dtype=np.int64))
    train_eps = np.setdiff1d(eps, val_eps)
    ok = table.count >= min_cloud_points
    rows = np.arange(len(table))
    train_rows = rows[np.isin(table.episode, train_eps) & ok]
    val_rows = rows[np.isin(table.episode, val_eps) & ok]
    if len(train_rows) == 0:
        raise InputError(
            f"{table.root}: no training frames with >= {min_cloud_points} cloud points "
            f"({keys.POINTCLOUD_COUNT}); lower data.min_cloud_points or check the point clouds"
        )
    if len(val_eps) == 0:
        log.warning("%s: only %d episode(s); training without a validation split", table.root, len(eps))
    return Split(train_rows, val_rows, tuple(int(e) for e in train_eps), tuple(int(e) for e in val_eps))


def _episode_tasks(root: Path, episodes: np.ndarray) -> list[str]:
    """The task of each episode for :func:`split_episodes` (``meta/flowkit/episode_*.json: task``), or
    one common task when any is unknown: never LeRobot's loader, which would try the hub for a missing
    folder."""
    from flowkit.dataset.meta import read_episode_metas

    try:
        metas = read_episode_metas(root)
    except (InputError, OSError) as exc:
        log.warning("%s: episode metadata unreadable (%s); splitting all episodes as one task", root, exc)
        return [""] * len(episodes)
    tasks = [metas.get(int(e), {}).get("task") for e in episodes]
    if any(not isinstance(t, str) or not t for t in tasks):
        return [""] * len(episodes)
    return [str(t) for t in tasks]
