"""rerun views of cached extraction outputs: every stage of an episode, read from the stage cache only.

Frames are re-decoded from the recording named in ``episodes/<ep>/episode.json`` (or read from a cached
``rectify`` entry); no stage is recomputed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from flowkit.errors import InputError
from flowkit.etl.cache import StageCache
from flowkit.viz import stages as vstages
from flowkit.viz.rr import Rec, close, open_recording


def cached_episodes(cache_dir: Path) -> list[str]:
    """Episode names in a stage cache, naturally sorted."""
    from flowkit.io.paths import natural_key

    d = Path(cache_dir) / "episodes"
    if not d.exists():
        return []
    return sorted((p.name for p in d.iterdir() if p.is_dir() and (p / "episode.json").exists()),
                  key=natural_key)


def log_cached_episode(rec: Rec, cache_dir: Path, episode: str, stages: Iterable[str] = ()) -> list[str]:
    """Log every cached stage of ``episode`` (or only ``stages``); returns the stages logged."""
    cache = StageCache(Path(cache_dir))
    ep_dir = cache.root / "episodes" / episode
    rec_path = ep_dir / "episode.json"
    if not rec_path.exists():
        raise InputError(f"{ep_dir}: no such cached episode; known: {cached_episodes(cache_dir)}")
    info = json.loads(rec_path.read_text())
    wanted = set(stages)
    present = [p.name for p in sorted(ep_dir.iterdir()) if p.is_dir() and not p.name.startswith(".")]
    entries = {}
    for name in present:
        if wanted and name not in wanted:
            continue
        entry, _ = cache.lookup(episode, name, None, verify="size")
        if entry is not None:
            entries[name] = entry
    if wanted - set(entries):
        raise InputError(f"episode {episode}: stage(s) {sorted(wanted - set(entries))} are not cached in "
                         f"{ep_dir}; cached: {sorted(present)}. Run flowkit extract --until STAGE first")
    from flowkit.calib.rectify import compute_rectification
    from flowkit.calib.stereo import StereoCalibration

    calib = StereoCalibration.from_dict(info["calibration"], source=info.get("calibration_source", str(rec_path)))
    alpha = 0.0
    if "rectify" in entries:
        alpha = float(entries["rectify"].manifest["config"].get("alpha", 0.0))
    rect = compute_rectification(calib, alpha=alpha)
    vstages.log_rig(rec, rect.K_rect, rect.baseline_m, rect.T_world_rect, tuple(info["image_size"]))
    arrays = {n: e.load_all() for n, e in entries.items()}
    frames = _frames(info, rect, entries.get("rectify"))
    extraction_loggers = _extraction_loggers()
    for t in range(int(info["num_frames"])):
        rec.frame(t)
        left = None
        try:
            left, right = next(frames)
            vstages.log_frames(rec, left, right)
        except StopIteration:
            pass
        if "disparity" in arrays:
            vstages.log_disparity(rec, arrays["disparity"]["disparity_px"][t])
        if "depth" in arrays:
            vstages.log_depth(rec, arrays["depth"]["depth_m"][t], rect.K_rect, rect.T_world_rect, left)
        for name, fn in extraction_loggers.items():
            if name in arrays:
                fn(rec, arrays[name], t, K_rect=rect.K_rect)
    return sorted(entries)


def _frames(info: dict, rect, rectify_entry):
    if rectify_entry is not None and "left" in rectify_entry.manifest["arrays"]:
        left, right = rectify_entry.load("left"), rectify_entry.load("right")
        return iter(zip(left, right, strict=False))
    from flowkit.io import discover_episodes, open_source

    try:
        specs = [s for s in discover_episodes(Path(info["path"])) if s.name == info["episode"]] or \
            discover_episodes(Path(info["path"]))
        source = open_source(specs[0], left_topic=info.get("left_topic"), right_topic=info.get("right_topic"),
                             stamp_tolerance_s=info.get("stamp_tolerance_s"), stamp_offset_s=info.get("stamp_offset_s"))
    except Exception:  # recording moved away: show the arrays without images
        return iter(())
    return (rect.rectify(f.left, f.right) for f in source.frames(0, info.get("num_frames")))


def _extraction_loggers() -> dict:
    import importlib

    try:
        extraction = importlib.import_module("flowkit.viz.extraction")
    except ModuleNotFoundError as exc:
        if exc.name != "flowkit.viz.extraction":
            raise
        return {}
    out = {}
    for name in ("masks", "queries", "tracks2d", "lift3d", "splines", "tools", "contact", "pointclouds"):
        fn = getattr(extraction, f"log_{name}", None)
        if fn is not None:
            out[name] = fn
    return out


def log_extraction(report, *, save: Path | None, spawn: bool) -> Path | None:
    """Log every successful episode of an extraction report; returns the .rrd path when one was written."""
    rec, path = open_recording("extract", save=save, spawn=spawn)
    for e in report.episodes:
        if e.ok:
            log_cached_episode(rec, report.cache_dir, e.episode)
    close(rec)
    return path
