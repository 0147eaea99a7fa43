"""Glue from the extraction cache to the LeRobot writer: one :class:`LazyEpisode` per extracted episode.

The runner calls :func:`write_dataset_from_cache` after the stages; episodes already in the dataset are
skipped without touching their cache entries, so a re-run on a grown input folder adds only the new ones.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.dataset.checks import check_episode
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import (
    EpisodeArrays,
    LazyEpisode,
    load_gt_actions,
    pad_queries,
    recording_robot_type,
)
from flowkit.dataset.writer import WriteResult, write_dataset
from flowkit.errors import ConfigError, FlowkitError
from flowkit.etl.cache import StageCache

DEFAULT_HORIZON = 16


def _task_string(meta: dict[str, Any], episode: str, spec_path: Path, override: str | None) -> str:
    """The episode's task: ``--task``, else the recording meta the runner stored in ``episode.json`` (which
    holds the task :func:`flowkit.io.checks.resolve_task` chose), else, for caches from before that, the
    folder name."""
    from flowkit.io.checks import TASK_KEYS

    if override:
        return override
    for key in TASK_KEYS:
        if isinstance(meta.get(key), str) and meta[key].strip():
            return meta[key].strip()
    parent = spec_path.parent.name
    return parent or episode


def writer_config(dataset_section: dict[str, Any]) -> tuple[DatasetWriterConfig, int]:
    """The writer config and horizon H from a pipeline's ``dataset:`` section."""
    section = dict(dataset_section or {})
    horizon = int(section.pop("horizon", DEFAULT_HORIZON))
    if horizon < 1:
        raise ConfigError(f"dataset.horizon must be >= 1, got {horizon}")
    known = set(DatasetWriterConfig.__dataclass_fields__)
    unknown = sorted(set(section) - known)
    if unknown:
        raise ConfigError(f"pipeline dataset section: unknown field(s) {unknown}; known: {sorted(known | {'horizon'})}")
    return DatasetWriterConfig(**section), horizon


def cached_episode_arrays(cache_dir: Path, episode: str, *, spec, task: str, horizon: int,
                          pipeline_resolved: dict[str, Any], include_actions: bool | None) -> EpisodeArrays:
    """Build the writer's arrays for ``episode`` from its cache entries (frames re-decoded and rectified).

    The recording's kinematics (``gt/``, simulator recordings) are read unless ``include_actions`` is False,
    and its robot (``meta.json`` ``robot``) becomes ``robot_type``."""
    from flowkit.calib.rectify import compute_rectification
    from flowkit.calib.stereo import StereoCalibration
    from flowkit.io import open_source

    cache = StageCache(cache_dir)
    info = json.loads((cache.root / "episodes" / episode / "episode.json").read_text())

    def arrays(stage: str) -> dict[str, np.ndarray]:
        entry, why = cache.lookup(episode, stage, None, verify="size")
        if entry is None:
            raise ConfigError(f"episode {episode}: stage {stage} is not cached ({why or 'missing'}); "
                              "run flowkit extract without --until")
        return entry.load_all()

    splines, lift, contact, tools, clouds = (arrays(s) for s in ("splines", "lift3d", "contact", "tools", "pointclouds"))
    calib = StereoCalibration.from_dict(info["calibration"], source=info.get("calibration_source", "episode.json"))
    alpha = float(pipeline_resolved["stages"].get("rectify", {}).get("config", {}).get("alpha", 0.0))
    rect = compute_rectification(calib, alpha=alpha)
    source = open_source(spec, left_topic=info.get("left_topic"), right_topic=info.get("right_topic"),
                         stamp_tolerance_s=info.get("stamp_tolerance_s"), stamp_offset_s=info.get("stamp_offset_s"))
    # the frames the stages saw: an episode that ended early (a scene cut) has fewer than the recording
    frames = (rect.rectify(f.left, f.right) for f in source.frames(0, info.get("num_frames")))
    recording = spec.path if Path(spec.path).is_dir() else Path(spec.path).parent
    actions = None if include_actions is False else load_gt_actions(recording, required=bool(include_actions))
    vis = np.asarray(lift["visibility"], bool)
    quality = {"num_queries": int(vis.shape[1]),  # before padding: summaries count real queries only
               "queries_lost_at_end": float(1.0 - vis[-1].mean()) if vis.size else 1.0,
               "mean_visibility": float(vis.mean()) if vis.size else 0.0}
    arrays = EpisodeArrays(
        name=episode, task=task, fps=float(info["fps"]), horizon=horizon, frames=frames,
        points_obj_m=np.asarray(clouds["points_obj_m"], np.float32), count=np.asarray(clouds["count"]),
        queries_smooth_m=np.asarray(splines["queries_smooth_m"], np.float32),
        coverage=np.asarray(splines["coverage"], bool), visibility=vis,
        contact=np.asarray(contact["contact"], np.float32),
        jaw_midpoint_obj_m=np.asarray(tools["jaw_midpoint_obj_m"], np.float32),
        jaw_closed=np.asarray(tools["jaw_closed"], bool),
        origin_world_m=np.asarray(lift["origin_world_m"], np.float64),
        calibration=info["calibration"], config=pipeline_resolved, quality=quality,
        ee_pose_world=None if actions is None else actions[0],
        jaw_angle_rad=None if actions is None else actions[1],
        robot_type=recording_robot_type(info.get("meta") or {}),
    )
    # every episode of a dataset has the pipeline's K, even when its frame-0 mask gave fewer queries
    num_queries = pipeline_resolved["stages"].get("queries", {}).get("config", {}).get("num_queries")
    return pad_queries(arrays, int(num_queries)) if num_queries is not None else arrays


def write_dataset_from_cache(report, pipeline, opts, specs) -> WriteResult | None:
    """Write every successfully extracted episode of ``report`` into the LeRobot dataset at ``opts.out``."""
    return write_dataset_from_results(report.episodes, report.cache_dir, pipeline, opts, specs)


def write_dataset_from_results(results: Iterable[Any], cache_dir: Path, pipeline, opts, specs) -> WriteResult | None:
    """Write the successful episodes among ``results`` (runner ``EpisodeResult`` objects, in the order the
    dataset gets them) into the LeRobot dataset at ``opts.out``, reading each one's arrays from the stage
    cache at ``cache_dir``. ``results`` may be a generator that yields episodes as they finish extracting
    (the runner's overlapped writing); it is consumed lazily. None when no result was successful.
    """
    cfg, horizon = writer_config(pipeline.dataset)
    by_name = {s.name: s for s in specs}
    resolved = pipeline.resolved()

    def source(name: str) -> LazyEpisode:
        spec = by_name[name]
        info = json.loads((Path(cache_dir) / "episodes" / name / "episode.json").read_text())
        task = _task_string(info.get("meta", {}), name, Path(spec.path), opts.task)
        return LazyEpisode(name=name, loader=lambda: cached_episode_arrays(
            cache_dir, name, spec=spec, task=task, horizon=horizon, pipeline_resolved=resolved,
            include_actions=cfg.include_actions))

    sources = _checked_sources(results, source, Path(opts.out), cache_dir, include_actions=cfg.include_actions)
    first = next(sources, None)
    if first is None:
        return None
    repo_id = f"flowkit/{Path(opts.out).absolute().name}"
    return write_dataset(Path(opts.out), repo_id, itertools.chain([first], sources), cfg)


def _checked_sources(results: Iterable[Any], source, out: Path, cache_dir: Path, *,
                     include_actions: bool | None) -> Iterator[LazyEpisode]:
    """The successful results' episodes, each checked (:func:`flowkit.dataset.checks.check_episode`)
    before the writer gets it; a refused episode's result is marked failed with the reason and skipped,
    so the other episodes are still written. Episodes already in the dataset pass unloaded (the writer
    skips them)."""
    from flowkit.dataset.meta import dataset_meta_path, read_dataset_meta, read_layout
    from flowkit.dataset.writer import written_sources

    known: set[str] = set()
    dataset: tuple[Any, int] | None = None
    if dataset_meta_path(out).is_file():
        try:
            known = set(written_sources(out))
            dataset = (read_layout(out), int(read_dataset_meta(out)["fps"]))
        except (FlowkitError, KeyError, TypeError, ValueError):
            dataset = None  # the writer names the broken dataset
    for r in results:
        if not r.ok:
            continue
        lazy = source(r.episode)
        if r.episode in known:
            yield lazy
            continue
        try:
            arrays = lazy.load()
            w, h = json.loads((Path(cache_dir) / "episodes" / r.episode / "episode.json").read_text())["image_size"]
            dataset = check_episode(arrays, image_hw=(int(h), int(w)), include_actions=include_actions,
                                    dataset=dataset)
        except FlowkitError as exc:
            r.ok = False
            r.error = f"not written to the dataset: {exc}"
            continue
        except (OSError, KeyError, ValueError) as exc:  # a damaged cache entry or episode.json
            r.ok = False
            r.error = (f"not written to the dataset: cannot read its stage cache under {Path(cache_dir) / 'episodes' / r.episode} "
                       f"({type(exc).__name__}: {exc}); rerun flowkit extract with --force for this input")
            continue
        yield reloadable(arrays, lazy)


def reloadable(arrays: EpisodeArrays, lazy: LazyEpisode) -> LazyEpisode:
    """A source that hands out the already loaded (and checked) ``arrays`` once and loads ``lazy`` afresh after
    that: the writer's re-encoding after lost frames loads a source twice, and the first arrays' frame stream
    is consumed by then (it failed with "frames yielded no stereo pair")."""
    first = [arrays]

    def loader() -> EpisodeArrays:
        return first.pop() if first else lazy.load()

    return LazyEpisode(name=lazy.name, loader=loader)
