"""Summaries of a flowkit dataset: :func:`summarize` and a rich table renderer."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flowkit.dataset import keys
from flowkit.dataset.meta import read_dataset_meta, read_episode_metas
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.dataset.targets import episode_quality


@dataclass(frozen=True)
class EpisodeSummary:
    """One episode: LeRobot ``index``, ``source`` recording name, ``task``, ``frames``, its real
    ``queries`` (the dataset's K less padding) and the quality figures recomputed from the stored arrays
    of those queries only (see :func:`flowkit.dataset.targets.episode_quality`)."""

    index: int
    source: str
    task: str
    frames: int
    queries: int
    queries_lost: float
    mean_visibility: float
    contact_events: int
    valid_target_fraction: float


@dataclass(frozen=True)
class Summary:
    """A dataset at a glance: totals, tasks, features (key -> (dtype, shape)), layout and episodes."""

    root: Path
    fps: int
    num_episodes: int
    num_frames: int
    tasks: tuple[str, ...]
    features: dict[str, tuple[str, tuple[int, ...]]]
    layout: dict[str, Any]
    vcodec: str
    episodes: tuple[EpisodeSummary, ...]


def summarize(root: str | Path, *, video_backend: str | None = None) -> Summary:
    """Load the dataset at ``root`` through LeRobot and summarize it (no video is decoded)."""
    root = Path(root)
    dataset = load_dataset(root, video_backend=video_backend)
    flowkit_meta = read_dataset_meta(root)
    metas = read_episode_metas(root)
    episodes = []
    for index in range(dataset.meta.total_episodes):
        arr = episode_arrays(dataset, index, [keys.QUERY_VISIBILITY, keys.CONTACT, keys.CONTACT_FLOW_VALID])
        meta = metas.get(index, {})
        K = int(arr[keys.QUERY_VISIBILITY].shape[1])
        # padded queries (never covered, appended to reach the dataset's K) are no queries to lose
        real = _real_queries(meta, arr[keys.QUERY_VISIBILITY], K)
        q = episode_quality(arr[keys.QUERY_VISIBILITY][:, :real], arr[keys.CONTACT][:, :real],
                            arr[keys.CONTACT_FLOW_VALID][:, :real])
        episodes.append(
            EpisodeSummary(
                index=index,
                source=str(meta.get("source", "?")),
                task=str(meta.get("task", "?")),
                frames=q["frames"],
                queries=real,
                queries_lost=q["queries_lost"],
                mean_visibility=q["mean_visibility"],
                contact_events=q["contact_events"],
                valid_target_fraction=q["valid_target_fraction"],
            )
        )
    features = {
        key: (str(ft["dtype"]), tuple(int(s) for s in ft["shape"]))
        for key, ft in dataset.meta.features.items()
    }
    return Summary(
        root=root,
        fps=int(dataset.meta.fps),
        num_episodes=int(dataset.meta.total_episodes),
        num_frames=int(dataset.meta.total_frames),
        tasks=tuple(str(t) for t in dataset.meta.tasks.index),
        features=features,
        layout={k: flowkit_meta.get(k) for k in ("K", "N", "H", "n_tools", "image_hw", "n_arms")},
        vcodec=str(flowkit_meta.get("vcodec", "?")),
        episodes=tuple(episodes),
    )


def _real_queries(meta: dict[str, Any], visibility, K: int) -> int:
    """Real queries of an episode: ``num_queries`` of its meta/flowkit file (written since issue 12);
    for older datasets, K less the trailing queries visible at no frame."""
    import numpy as np

    recorded = meta.get("num_queries")
    if isinstance(recorded, int) and 0 <= recorded <= K:
        return recorded
    seen = np.flatnonzero(np.asarray(visibility).reshape(-1, K).any(axis=0))
    return int(seen[-1]) + 1 if seen.size else K


def render_summary(summary: Summary) -> Any:
    """A ``rich`` renderable (header, episode table, feature table) for ``Console().print``."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    layout = ", ".join(f"{k}={v}" for k, v in summary.layout.items())
    header = Text(
        f"{summary.root}: {summary.num_episodes} episodes, {summary.num_frames} frames at {summary.fps} fps, "
        f"{len(summary.tasks)} task(s), video {summary.vcodec}; {layout}"
    )
    episodes = Table(title="episodes")
    for col in (
        "index",
        "source",
        "task",
        "frames",
        "queries",
        "queries lost",
        "mean visibility",
        "contact events",
        "valid targets",
    ):
        episodes.add_column(col, justify="left" if col in ("source", "task") else "right")
    for ep in summary.episodes:
        episodes.add_row(
            str(ep.index),
            ep.source,
            ep.task,
            str(ep.frames),
            str(ep.queries),
            f"{ep.queries_lost:.1%}",
            f"{ep.mean_visibility:.3f}",
            str(ep.contact_events),
            f"{ep.valid_target_fraction:.1%}",
        )
    features = Table(title="features")
    features.add_column("key")
    features.add_column("dtype")
    features.add_column("shape", justify="right")
    for key, (dtype, shape) in summary.features.items():
        features.add_row(key, dtype, str(shape))
    return Group(header, episodes, features)
