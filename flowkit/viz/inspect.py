"""``flowkit inspect``: a summary table, or one episode in rerun, from a dataset or a stage cache."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flowkit.errors import InputError
from flowkit.viz.cache import cached_episodes, log_cached_episode
from flowkit.viz.rr import close, open_recording


@dataclass
class InspectResult:
    """What inspect produced: a rich table to print and/or the .rrd written."""

    table: Any = None
    rrd: Path | None = None


def _is_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").exists()


def _resolve_cache(path: Path) -> Path | None:
    from flowkit.etl.runner import default_cache_dir

    if (path / "episodes").is_dir():
        return path
    cand = default_cache_dir(path)
    if (cand / "episodes").is_dir():
        return cand
    return None


def _pick_episode(names: list[str], episode: str, where: Path) -> str:
    if episode in names:
        return episode
    try:
        i = int(episode)
    except ValueError:
        raise InputError(f"{where}: no episode {episode!r}; episodes: {names}") from None
    if not 0 <= i < len(names):
        raise InputError(f"{where}: episode index {i} out of range; there are {len(names)} episodes (0..{len(names) - 1})")
    return names[i]


def inspect_path(path: Path, *, episode: str | None = None, stages: tuple[str, ...] = (),
                 save: Path | None = None) -> InspectResult:
    """Summarise ``path`` (dataset or cache), or log one of its episodes to rerun (``save``: an .rrd)."""
    path = Path(path)
    if not path.exists() and _resolve_cache(path) is None:
        raise InputError(f"{path}: no such dataset or stage cache folder; pass the --out or --cache folder "
                         "of flowkit extract")
    if _is_dataset(path) and not stages:
        from flowkit.dataset import render_summary, summarize

        if episode is None:
            return InspectResult(table=render_summary(summarize(path)))
        return InspectResult(rrd=_view_dataset_episode(path, episode, save))
    cache = _resolve_cache(path)
    if cache is None:
        raise InputError(f"{path}: neither a flowkit dataset (meta/info.json) nor a stage cache (episodes/); "
                         "pass the --out or --cache folder of flowkit extract")
    names = cached_episodes(cache)
    if not names:
        raise InputError(f"{cache}: the stage cache holds no episodes yet; run flowkit extract first")
    if episode is None:
        return InspectResult(table=_cache_table(cache, names))
    name = _pick_episode(names, episode, cache)
    rec, rrd = open_recording(f"inspect-{name}", save=save, spawn=save is None)
    log_cached_episode(rec, cache, name, stages)
    close(rec)
    return InspectResult(rrd=rrd)


def _view_dataset_episode(path: Path, episode: str, save: Path | None) -> Path | None:
    import rerun as rr

    from flowkit.dataset import summarize
    from flowkit.viz.dataset import log_dataset_episode

    n = summarize(path).num_episodes
    try:
        index = int(episode)
    except ValueError:
        raise InputError(f"{path}: give the episode as an index (0-based), got {episode!r}") from None
    if not 0 <= index < n:
        raise InputError(f"{path}: episode index {index} out of range; the dataset has {n} episodes (0..{n - 1})")
    recording = rr.RecordingStream("flowkit", recording_id=f"dataset-episode-{index}")
    if save is None:
        try:
            recording.spawn()
        except Exception:  # headless: fall back to a file and say where
            save = Path(f"flowkit-episode-{index}.rrd").absolute()
    log_dataset_episode(path, index, recording=recording, save_path=save)
    recording.flush()
    return save


def _cache_table(cache: Path, names: list[str]):
    from rich.table import Table

    table = Table(title=f"stage cache {cache}")
    table.add_column("#", justify="right")
    table.add_column("episode")
    table.add_column("frames", justify="right")
    table.add_column("stages cached")
    for i, n in enumerate(names):
        d = cache / "episodes" / n
        info = json.loads((d / "episode.json").read_text())
        done = [p.name for p in sorted(d.iterdir()) if p.is_dir() and (p / "manifest.json").exists()]
        table.add_row(str(i), n, str(info.get("num_frames", "?")), ", ".join(done))
    return table
