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
        try:
            from flowkit.dataset import inspect as ds_inspect
        except ImportError:
            ds_inspect = None
        if ds_inspect is not None:
            if episode is None:
                return InspectResult(table=ds_inspect.summary_table(path))
            rrd = ds_inspect.view_episode(path, int(episode), save=save)
            return InspectResult(rrd=rrd)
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
