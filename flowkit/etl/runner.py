"""The extraction runner: discovers episodes, runs the pipeline's stages with caching, reports.

The runner owns everything that is not numerical: opening recordings and calibrations, streaming
rectified frames, cache lookups and atomic writes (:mod:`flowkit.etl.cache`), progress bars, episode
parallelism and the final summary. Stages stay pure (:mod:`flowkit.etl.stage`).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, FlowkitError, InputError, StageError
from flowkit.etl.cache import CacheEntry, RunLock, StageCache, file_sha256_memo, stable_json, stage_key
from flowkit.etl.context import EpisodeContext
from flowkit.etl.pipeline import Pipeline, load_pipeline
from flowkit.etl.stage import EpisodeStage, FrameStage, StageOutput

ProgressFn = Callable[[str, str, int, int], None]  # (episode, stage, done, total)


@dataclass(frozen=True, kw_only=True)
class ExtractOptions:
    """Everything ``flowkit extract`` needs; the CLI only fills this in."""

    input: Path
    """An episode (folder, video, MCAP) or a folder of episodes."""
    out: Path
    """Output folder: the LeRobot dataset is written here; the stage cache lives beside it."""
    cache: Path | None = None
    """Stage cache folder; default ``<out>.flowkit-cache`` beside ``out`` (outside the dataset, so LeRobot
    neither reads nor uploads it)."""
    pipeline: str | Path = "default"
    """Pipeline name in ``pipelines/`` or a YAML path."""
    overrides: tuple[str, ...] = ()
    """``stage.field=value`` overrides of the pipeline."""
    until: str | None = None
    """Stop after this stage."""
    from_stage: str | None = None
    """Recompute this stage and every later one, even when cached."""
    force: bool = False
    """Recompute every stage."""
    workers: int = 1
    """Episodes processed in parallel processes."""
    frame_memory_mb: int = 1024
    """Keep an episode's decoded frames in memory between the stages that read them when they fit in this
    many MiB (1.8 MB per 640x480 stereo frame: ~560 frames); longer episodes are re-decoded per stage.
    0 always re-decodes."""
    threads: int | None = None
    """OpenCV / OpenMP threads per process; None: the machine's cores divided by ``workers`` (at least 1)."""
    calibration: Path | None = None
    """Calibration file for every episode, instead of the one found next to each recording."""
    calibration_crop: tuple[int, int, int, int] | None = None
    """``(x, y, width, height)``, pixels of the calibrated image: the recording is this window of the images
    the calibration was made on (both eyes); shifts ``cx, cy`` by ``-x, -y``. Applied before
    ``calibration_scale`` (:func:`flowkit.calib.adapt.fit_calibration`)."""
    calibration_scale: float | None = None
    """The recording's images are the calibrated ones (after ``calibration_crop``) resized by this factor:
    multiplies ``fx, fy, cx, cy`` (pixel-centre convention) and the image size."""
    left_topic: str | None = None
    """MCAP left image topic (auto-detected when None)."""
    right_topic: str | None = None
    """MCAP right image topic (auto-detected when None)."""
    stamp_tolerance_s: float | None = None
    """MCAP left/right pairing tolerance (default: half the median frame period)."""
    stamp_offset_s: float | None = None
    """MCAP / ROS bag right-minus-left header stamp offset, seconds (default: estimated, flowkit.io.stamps)."""
    verify: str = "full"
    """Cache verification: ``full`` (sha256 of every file) or ``size``."""
    rerun_save: Path | None = None
    """Save a rerun recording of every stage of every episode to this .rrd file."""
    rerun_spawn: bool = False
    """Stream to a rerun viewer (spawned) while running."""
    write_dataset: bool = True
    """Write the LeRobot dataset into ``out`` when the pipeline has the stages it needs."""
    overlap_write: bool = True
    """With several episodes, write each finished one into the dataset (in a thread of this process)
    while the next ones extract in worker processes, instead of writing them all after the last one.
    The dataset is the same either way (episodes in input order)."""
    scene_cuts: str = "end"
    """``end``: an episode ends at its first scene cut (:mod:`flowkit.io.cuts`), and where its object mask stays
    empty to the end (the object is lost), with a warning, instead of tracking its frame-0 queries into
    unrelated images; ``off``: no check."""
    task: str | None = None
    """Task string for every episode (default: meta.json of the recording, else the folder name)."""
    executor: str = "local"
    """Where episodes run: ``local`` (this process, or ``workers`` processes) or ``ray`` (Ray tasks of
    ``threads`` CPUs each, default 1, :mod:`flowkit.etl.executors`; the cache must be on a filesystem every
    node shares)."""
    ray_address: str | None = None
    """With ``executor="ray"``: ``auto`` (the running cluster this machine belongs to), ``host:port`` of
    its head, or None (start a Ray instance on this machine for the run)."""

    def __post_init__(self) -> None:
        from flowkit.etl.executors import EXECUTORS  # imports no executor itself (Ray loads on use)

        if self.executor not in EXECUTORS:
            raise ConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.ray_address is not None and self.executor != "ray":
            raise ConfigError(f"--address {self.ray_address!r} is for --executor ray; add --executor ray or drop it")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.frame_memory_mb < 0:
            raise ConfigError(f"frame_memory_mb must be >= 0, got {self.frame_memory_mb}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"threads must be >= 1 or None, got {self.threads}")
        if self.scene_cuts not in ("end", "off"):
            raise ConfigError(f"--scene-cuts must be 'end' or 'off', got {self.scene_cuts!r}")
        if self.verify not in ("full", "size"):
            raise ConfigError(f"verify must be 'full' or 'size', got {self.verify!r}")
        from flowkit.calib.adapt import check_crop_and_scale

        check_crop_and_scale(self.calibration_crop, self.calibration_scale)
        if self.until and self.from_stage and self.until == self.from_stage:
            pass

    @property
    def cache_dir(self) -> Path:
        return Path(self.cache) if self.cache is not None else default_cache_dir(self.out)


def default_workers() -> int:
    """``flowkit extract``'s default ``--workers``: one episode process per core, at most 8.

    Most stages run on one core (Python loops, single-threaded OpenCV calls), so episodes in parallel
    use a 2-core machine much better than threads: 9.5-9.9 -> 14.3-15.0 stereo frames/s on 4 episodes
    at 640x480 here (docs/benchmarks.md). A single episode always runs in this process.
    """
    return max(1, min(os.cpu_count() or 1, 8))


def default_cache_dir(out: Path) -> Path:
    """The default stage cache of an output folder: ``<out>.flowkit-cache`` next to it."""
    out = Path(out).absolute()
    return out.parent / f"{out.name}.flowkit-cache"


@dataclass
class StageRun:
    """How one stage went on one episode."""

    stage: str
    status: str  # "computed" | "cached"
    seconds: float = 0.0
    """Wall time of computing the stage (decoding and rectifying the frames it reads, loading its inputs,
    writing and hashing its cache entry included); 0 when cached."""
    cpu_seconds: float = 0.0
    """CPU time of this process over the same span (all its threads)."""
    frames: int = 0
    warnings: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    """The stage's JSON metadata (from its manifest when cached), e.g. the stereo check's figures."""


@dataclass
class EpisodeResult:
    """How one episode went."""

    episode: str
    path: str
    ok: bool
    num_frames: int = 0
    stages: list[StageRun] = field(default_factory=list)
    error: str | None = None
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class ExtractReport:
    """The outcome of :func:`extract`."""

    episodes: list[EpisodeResult]
    cache_dir: Path
    out: Path
    pipeline: dict[str, Any]
    dataset: Any = None
    dataset_tail_s: float = 0.0
    """Seconds the dataset writer still ran after the last episode was extracted (all of its time when
    writing is not overlapped): what writing added to the run's wall time."""
    rerun_path: Path | None = None

    @property
    def ok(self) -> bool:
        return all(e.ok for e in self.episodes)

    @property
    def failed(self) -> list[EpisodeResult]:
        return [e for e in self.episodes if not e.ok]


# --------------------------------------------------------------------------------------------- episode


def _prompts_for(source, episode: str):
    path = source.prompts_path()
    if path is None:
        return None, None
    from flowkit.etl.prompts import load_prompts  # the extraction stages' prompt format

    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return load_prompts(Path(path), episode=episode), digest


def _calibration_for(source, opts: ExtractOptions, warnings: list[str] | None = None):
    """The episode's calibration fitted to its images: ``opts.calibration_crop`` / ``calibration_scale``
    applied, the size checked; a file without an image size takes the recording's, with a warning."""
    from flowkit.calib.adapt import calibration_size_before, describe_flags, fit_calibration
    from flowkit.calib.loaders import load_calibration

    w, h = (int(v) for v in source.image_size)
    crop, scale = opts.calibration_crop, opts.calibration_scale
    flags = describe_flags(crop, scale)
    size_kw = {
        "default_image_size": calibration_size_before((w, h), crop_px=crop, scale=scale),
        "default_image_size_from": f"the recording {source.spec.name} ({w}x{h} left image"
                                   + (f", with {flags} undone)" if flags else ")"),
        "warn": warnings.append if warnings is not None else None,
    }
    path = opts.calibration if opts.calibration is not None else source.calibration_path()
    if path is None and source.spec.kind == "mcap":
        path = source.spec.path if source.spec.path.is_file() else source.spec.files[0]
    if path is not None:
        return fit_calibration(load_calibration(Path(path), **size_kw), (w, h), crop_px=crop, scale=scale,
                               what=f"episode {source.spec.name} left image")
    if source.spec.kind in ("rosbag1", "rosbag2"):  # CameraInfo topics of the bag
        return fit_calibration(source.embedded_calibration(), (w, h), crop_px=crop, scale=scale,
                               what=f"episode {source.spec.name} left image")
    raise InputError(
        f"episode {source.spec.name}: no calibration found next to {source.spec.path} "
        "(expected calibration.json, calibration.yaml, calib.yaml, stereo.yaml or a left/right camera_info "
        "pair); put one there or pass --calibration FILE"
    )


def _episode_meta(source, opts: ExtractOptions, warnings: list[str] | None) -> dict[str, Any]:
    """``meta.json`` of the recording; with ``warnings`` (a dataset is written), its ``task`` resolved by
    :func:`flowkit.io.checks.resolve_task` (prompts.json, else the folder name with a warning)."""
    meta = _read_meta(source)
    if warnings is None:
        return meta
    from flowkit.io.checks import resolve_task

    choice = resolve_task(source, meta, override=opts.task)
    if choice.warning:
        warnings.append(choice.warning)
    return {**meta, "task": choice.task} if choice.origin in ("prompts.json", "folder name") else meta


def _read_meta(source) -> dict[str, Any]:
    d = source.spec.path if source.spec.path.is_dir() else source.spec.path.parent
    p = d / "meta.json"
    if p.exists():
        try:
            meta = json.loads(p.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:  # JSONDecodeError is a ValueError
            raise InputError(f"{p}: not valid JSON ({type(exc).__name__}: {str(exc)[:120]}); fix or remove it") from None
        if not isinstance(meta, dict):
            raise InputError(f"{p}: expected a JSON object such as {{\"task\": \"...\"}}, got {type(meta).__name__}; "
                             "fix or remove it")
        return meta
    return {}


class _FrameFeeder:
    """Streams rectified frames (re-decoded, from memory, or from a cached rectify entry) plus upstream
    per-frame slices.

    When the whole episode fits in ``memory_bytes`` (rectified left + raw right images), the first stage
    pass that decodes the recording keeps the frames, read-only, and later stages (disparity, tracks2d)
    read them from memory instead of decoding and rectifying again; longer recordings stream as before.
    """

    def __init__(self, source, rect, num_frames: int, cached_frames: CacheEntry | None, memory_bytes: int = 0):
        self.source = source
        self.rect = rect
        self.num_frames = num_frames
        self.cached = cached_frames
        w, h = rect.image_size
        self.keep = memory_bytes > 0 and num_frames * w * h * 3 * 2 <= memory_bytes
        self._kept: list[tuple[np.ndarray, np.ndarray]] | None = None

    def frames(self, per_frame: dict[str, np.ndarray], want_images: bool) -> Iterator[dict[str, np.ndarray]]:
        if want_images and self.cached is not None:
            left_all = self.cached.load("left")
            right_all = self.cached.load("right")
            images = ((left_all[t], right_all[t], None) for t in range(self.num_frames))
        elif want_images and self._kept is not None:
            images = ((left, None, self._right_eye(raw)) for left, raw in self._kept)
        elif want_images:
            images = self._rectified()
        else:
            images = ((None, None, None) for _ in range(self.num_frames))
        t = -1
        for t, (left, right, right_eye) in enumerate(images):
            if t >= self.num_frames:
                raise InputError(f"episode {self.source.spec.name}: the recording yields more frames than "
                                 f"the {self.num_frames} it declared ({self.source.spec.path})")
            item = _FrameItem(right_eye)
            if left is not None:
                item["left"] = left
            if right is not None:
                item["right"] = right
            for k, arr in per_frame.items():
                item[k] = arr[t]
            yield item
        if t + 1 != self.num_frames:
            raise InputError(
                f"episode {self.source.spec.name}: the recording declared {self.num_frames} frames but only "
                f"{t + 1} could be decoded ({self.source.spec.path}); the file is probably truncated: re-export it"
            )

    def _right_eye(self, raw_right: np.ndarray) -> _RightEye:
        return _RightEye(raw_right, self.rect.map_right)

    def _rectified(self) -> Iterator[tuple[np.ndarray, None, _RightEye]]:
        """Rectified left images, with the right one rectified only when a stage asks for it."""
        rect = self.rect
        kept: list[tuple[np.ndarray, np.ndarray]] | None = [] if self.keep else None
        for f in self.source.frames():
            raw_l, raw_r = np.asarray(f.left), np.asarray(f.right)
            h, w = raw_l.shape[:2]
            if (w, h) != rect.image_size or raw_r.shape[:2] != (h, w):
                rect.rectify(raw_l, raw_r)  # raises the calibration's size error
            left = cv2.remap(raw_l, *rect.map_left, interpolation=cv2.INTER_LINEAR)
            if kept is not None:
                # Read-only: a stage that wrote into its input would corrupt the next stage's frames.
                left.flags.writeable = False
                raw_r = raw_r.copy() if not raw_r.flags.owndata else raw_r
                raw_r.flags.writeable = False
                kept.append((left, raw_r))
            yield left, None, self._right_eye(raw_r)
        if kept is not None and len(kept) == self.num_frames:
            self._kept = kept  # complete passes only


class _RightEye:
    """The raw right image of one frame and the rectification maps, remapped on demand.

    ``full()`` is byte-identical to :meth:`flowkit.calib.rectify.Rectification.rectify`'s right image
    (same maps, same call); ``region(box)`` remaps only the box: ``cv2.remap`` computes every output
    pixel from its own map entries, so the crop equals the same crop of ``full()``.
    """

    __slots__ = ("raw", "maps")

    def __init__(self, raw: np.ndarray, maps: tuple[np.ndarray, np.ndarray]):
        self.raw = raw
        self.maps = maps

    def full(self) -> np.ndarray:
        return cv2.remap(self.raw, *self.maps, interpolation=cv2.INTER_LINEAR)

    def region(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        mx, my = (np.ascontiguousarray(m[y0:y1, x0:x1]) for m in self.maps)
        return cv2.remap(self.raw, mx, my, interpolation=cv2.INTER_LINEAR)


class _FrameItem(dict):
    """One frame's arrays for a stage; ``"right"`` is rectified on first access.

    Masks and point tracking read only the left image, so their passes skip the right eye's remap
    (byte-identical to :meth:`flowkit.calib.rectify.Rectification.rectify`: same maps, same call).
    Disparity matches only boxes around the masks and asks for just those with :meth:`right_region`.
    """

    def __init__(self, right_eye: _RightEye | None):
        super().__init__()
        self._right_eye = right_eye

    def right_region(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1``, columns ``x0:x1`` of the rectified right image, remapping only that box
        when the whole image has not been rectified yet."""
        if not super().__contains__("right") and self._right_eye is not None:
            return self._right_eye.region(x0, y0, x1, y1)
        return self["right"][y0:y1, x0:x1]

    def __missing__(self, key: str) -> np.ndarray:
        if key == "right" and self._right_eye is not None:
            value = self._right_eye.full()
            self._right_eye = None
            self["right"] = value
            return value
        raise KeyError(key)

    def __contains__(self, key: object) -> bool:
        return super().__contains__(key) or (key == "right" and self._right_eye is not None)

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default


class _EndEarly(Exception):  # control flow inside run_episode, never raised out of it
    """The object is lost from ``frame`` on: run the episode again on its first ``frame`` frames."""

    def __init__(self, frame: int):
        super().__init__(frame)
        self.frame = frame


def object_lost_from(object_mask) -> int | None:
    """The frame from which an episode's object mask stays empty to the end (the object left the view or the
    masks stage lost it), or None when it is seen in the last frame. ``object_mask``: (T, H, W)."""
    seen = [bool(np.any(object_mask[t])) for t in range(len(object_mask))]
    if not any(seen):
        return None  # nothing to end at: the masks stage already fails or warns for an object never seen
    last = max(t for t, v in enumerate(seen) if v)
    return last + 1 if last + 1 < len(seen) else None


def run_episode(spec, pipeline: Pipeline, opts: ExtractOptions, progress: ProgressFn | None = None, *,
                frame_limit: int | None = None) -> EpisodeResult:
    """Run the pipeline on one episode, reusing valid cache entries. Never raises for episode errors.

    With ``opts.scene_cuts == "end"`` the episode ends at its first scene cut, and where its object mask stays
    empty to the end (the episode is run again on the frames before; ``frame_limit`` is that run's length).
    """
    t0 = time.perf_counter()
    result = EpisodeResult(episode=spec.name, path=str(spec.path), ok=False)
    stage_name = None
    try:
        from flowkit.calib.rectify import compute_rectification
        from flowkit.io import open_source

        source = open_source(spec, left_topic=opts.left_topic, right_topic=opts.right_topic,
                             stamp_tolerance_s=opts.stamp_tolerance_s, stamp_offset_s=opts.stamp_offset_s)
        result.warnings.extend(getattr(source, "warnings", []))
        makes_dataset = opts.write_dataset and _pipeline_makes_dataset(pipeline, opts)
        if makes_dataset:  # before any stage runs: LeRobot needs an integer fps
            from flowkit.io.checks import check_dataset_fps

            check_dataset_fps(source)
        if len(source) == 0:
            raise InputError(f"episode {spec.name}: {spec.path} holds no frames; remove it or re-record it")
        result.num_frames = len(source)
        calib = _calibration_for(source, opts, result.warnings)
        w, h = source.image_size
        calib.check_image_size(w, h, what=f"episode {spec.name} left image")
        if opts.scene_cuts == "end":  # after the cheap checks: it decodes the left video once (then cached)
            source = _end_at_scene_cut(source, StageCache(opts.cache_dir), result.warnings)
        if opts.scene_cuts == "end" and frame_limit is None:
            known = _known_object_loss(source, StageCache(opts.cache_dir), pipeline.at_image_width(int(w)))
            if known is not None:  # an earlier run found the object lost: start on the shortened episode
                return run_episode(spec, pipeline, opts, progress, frame_limit=known) if known >= 2 else \
                    _object_lost_too_early(result, spec, known, t0)
        if frame_limit is not None and frame_limit < len(source):
            from flowkit.io.source import TruncatedSource

            result.warnings.append(
                f"the object is lost from frame {frame_limit} of {spec.path} on (its mask stays empty to the end: it "
                f"left the view, or the masks stage lost it): the episode ends at frame {frame_limit - 1} so that its "
                "queries are not tracked into images without it; check the prompts, or use masks: sam2 if the "
                "object is still there (--scene-cuts off disables the check)")
            source = TruncatedSource(source, frame_limit)
        num_frames = len(source)
        result.num_frames = num_frames
        pipeline = pipeline.at_image_width(int(w))  # pixel lengths for this episode's images (cache keys too)
        alpha = 0.0
        if "rectify" in pipeline.stage_names:
            alpha = float(pipeline.stages[pipeline.index("rectify")].config.alpha)
        rect = compute_rectification(calib, alpha=alpha)
        prompts, prompts_digest = None, None
        if any("prompts" in s.cls.inputs for s in pipeline.stages):
            prompts, prompts_digest = _prompts_for(source, spec.name)
        ctx = EpisodeContext(episode=spec.name, num_frames=num_frames, fps=float(source.fps),
                             image_size=(int(w), int(h)), calibration=calib, rect=rect, prompts=prompts,
                             meta=_episode_meta(source, opts, result.warnings if makes_dataset else None),
                             recording_dir=Path(spec.path) if Path(spec.path).is_dir() else Path(spec.path).parent)
        cache = StageCache(opts.cache_dir)
        cache.clean_stale(spec.name)
        _write_episode_record(cache, spec, source, calib, opts, ctx)
        frames_key = hashlib.sha256(stable_json({
            "source": source.fingerprint(), "calibration": calib.fingerprint(), "alpha": alpha,
            "kind": spec.kind, "topics": [opts.left_topic, opts.right_topic], "tol": opts.stamp_tolerance_s,
        }).encode()).hexdigest()
        keys: dict[str, str] = {"frames": frames_key}
        if prompts_digest is not None:
            keys["prompts"] = prompts_digest
        entries: dict[str, CacheEntry] = {}
        last = pipeline.index(opts.until) if opts.until else len(pipeline.stages) - 1
        first_forced = 0 if opts.force else (pipeline.index(opts.from_stage) if opts.from_stage else None)
        feeder = _FrameFeeder(source, rect, num_frames, None, memory_bytes=opts.frame_memory_mb << 20)
        for i, spec_stage in enumerate(pipeline.stages[: last + 1]):
            stage_name = spec_stage.name
            cls = spec_stage.cls
            reads = [n for n in cls.inputs] + [n for n in cls.optional_inputs if n in pipeline.stage_names[:i]]
            for n in reads:
                if n == "prompts" and prompts is None:
                    raise InputError(
                        f"episode {spec.name}: stage {stage_name} needs frame-0 prompts but there is no "
                        f"prompts.json next to {spec.path}; write one (see schemas/prompts.schema.json)")
            input_keys = {n: keys[n] for n in reads}
            files = spec_stage.build().external_files(ctx)
            if files:  # side files the stage reads (a recorded pose stream): their content is part of the key
                input_keys["files"] = {str(p): file_sha256_memo(p) if Path(p).is_file() else "missing" for p in files}
            key = stage_key(stage=stage_name, impl=spec_stage.impl, version=cls.version,
                            config=spec_stage.config.to_dict(), inputs=input_keys)
            forced = first_forced is not None and i >= first_forced
            if not forced:
                entry, why = cache.lookup(spec.name, stage_name, key, verify=opts.verify)
                if why:
                    result.warnings.append(why)
                if entry is not None:
                    keys[stage_name] = key
                    entries[stage_name] = entry
                    _check_object_kept(stage_name, entry, opts, frame_limit, cache, source)
                    result.stages.append(StageRun(stage_name, "cached", warnings=entry.manifest.get("warnings", []),
                                                  meta=entry.manifest.get("meta", {})))
                    if stage_name == "rectify" and "left" in entry.manifest["arrays"]:
                        feeder.cached = entry
                    continue
            ts, cs = time.perf_counter(), time.process_time()
            entry, out = _compute_stage(spec_stage, ctx, cache, entries, reads, feeder, key, input_keys,
                                        progress=(lambda d, n, s=stage_name: progress(spec.name, s, d, n))
                                        if progress else None)
            keys[stage_name] = key
            entries[stage_name] = entry
            _check_object_kept(stage_name, entry, opts, frame_limit, cache, source)
            if stage_name == "rectify" and "left" in entry.manifest["arrays"]:
                feeder.cached = entry
            result.stages.append(StageRun(stage_name, "computed", seconds=time.perf_counter() - ts,
                                          cpu_seconds=time.process_time() - cs, frames=num_frames,
                                          warnings=list(out.warnings), meta=dict(out.meta)))
            result.warnings.extend(f"{stage_name}: {w}" for w in out.warnings)
        stage_name = None
        result.ok = True
    except _EndEarly as end:
        if end.frame < 2:
            return _object_lost_too_early(result, spec, end.frame, t0)
        again = run_episode(spec, pipeline, opts, progress, frame_limit=end.frame)
        again.seconds += time.perf_counter() - t0
        return again
    except FlowkitError as exc:
        result.error = str(exc) if stage_name is None or isinstance(exc, StageError) else f"stage {stage_name}: {exc}"
    except OSError as exc:  # a full disk, a read-only cache, an unreadable recording: say which file
        cache = Path(opts.cache_dir).absolute()
        in_cache = not exc.filename or cache in Path(os.path.abspath(exc.filename)).parents
        what = "the stage cache" if in_cache else "the recording"
        result.error = f"stage {stage_name or '-'}: {os_error_message(exc, opts.cache_dir, what)}"
    except Exception as exc:  # an unexpected failure: report it with its traceback, keep going
        tb = traceback.format_exc(limit=6)
        result.error = f"stage {stage_name or '-'}: unexpected {type(exc).__name__}: {exc}\n{tb}"
    result.seconds = time.perf_counter() - t0
    return result


def os_error_message(exc: OSError, folder: Path, what: str) -> str:
    """``exc`` as a sentence naming the file (or, when the OS gave none, ``folder``) and the fix.

    ``No space left on device`` used to arrive without any file name; a read-only output as a raw
    ``OSError`` traceback.
    """
    import errno

    where = exc.filename if exc.filename else f"{what} {folder}"
    reason = exc.strerror or str(exc) or type(exc).__name__
    fix = {errno.ENOSPC: f"free disk space there, or put {what} on another disk",
           errno.EDQUOT: f"free disk space there, or put {what} on another disk",
           errno.EROFS: f"the file system is read-only: put {what} somewhere writable",
           errno.EACCES: "check its permissions (or choose a folder you can write)",
           errno.EPERM: "check its permissions (or choose a folder you can write)"}.get(
               exc.errno, "check the path, its permissions and the free disk space")
    if what == "the stage cache":
        fix += " (--cache FOLDER)"
    elif what == "the dataset":
        fix += " (--out FOLDER)"
    return f"cannot write or read {where}: {reason}; {fix}"


OBJECT_LOST_FILE = "object_lost.json"
"""``episodes/<ep>/object_lost.json``: the lost-object check of the episode's last masks entry (its key, and
from which frame the object is lost, or null), keyed by the recording's fingerprint and the masks stage: a
cached run reads the verdict instead of the masks, and a run on a recording whose object was lost starts on the
shortened episode at once and finds its stage entries."""


def _object_lost_too_early(result: EpisodeResult, spec, frame: int, t0: float) -> EpisodeResult:
    result.error = (f"episode {spec.name}: the object mask is empty from frame {frame} on, leaving fewer than 2 "
                    "frames; check the prompts (or --scene-cuts off)")
    result.seconds = time.perf_counter() - t0
    return result


def _check_object_kept(stage_name: str, entry: CacheEntry, opts: ExtractOptions, frame_limit: int | None,
                       cache: StageCache, source) -> None:
    """After the masks stage: raise :class:`_EndEarly` when the object is lost before the episode's end."""
    if stage_name != "masks" or opts.scene_cuts != "end" or frame_limit is not None:
        return
    if "object_mask" not in entry.manifest.get("arrays", {}):
        return
    path = cache.root / "episodes" / source.spec.name / OBJECT_LOST_FILE
    try:  # this masks entry was checked before (a cached run): its verdict, without reading the masks again
        rec = json.loads(path.read_text())
        checked = isinstance(rec, dict) and rec.get("masks_key") == entry.key and "lost_from" in rec
        lost = rec["lost_from"] if checked else None
    except (OSError, ValueError):
        checked, lost = False, None
    if not checked:
        lost = object_lost_from(entry.load("object_mask"))
        rec = {"fingerprint": source.fingerprint(), "masks": _masks_identity(entry.manifest), "masks_key": entry.key,
               "lost_from": lost}
        _atomic_write_text(path, json.dumps(rec, sort_keys=True, default=str) + "\n")
    if lost is not None:
        raise _EndEarly(int(lost))


def _masks_identity(manifest_or_spec) -> dict:
    """What makes two masks runs the same (impl, version, config), from a manifest or a pipeline stage."""
    if isinstance(manifest_or_spec, dict):
        m = manifest_or_spec
        return json.loads(json.dumps({"impl": m.get("impl"), "version": m.get("stage_version"),
                                      "config": m.get("config")}, sort_keys=True, default=str))
    st = manifest_or_spec
    return json.loads(json.dumps({"impl": st.impl, "version": st.cls.version, "config": st.config.to_dict()},
                                 sort_keys=True, default=str))


def _known_object_loss(source, cache: StageCache, pipeline: Pipeline) -> int | None:
    """The frame from which this recording's object was found lost by an earlier run with the same masks
    stage, else None."""
    if "masks" not in pipeline.stage_names:
        return None
    path = cache.root / "episodes" / source.spec.name / OBJECT_LOST_FILE
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    same = (isinstance(rec, dict) and rec.get("fingerprint") == source.fingerprint()
            and rec.get("masks") == _masks_identity(pipeline.stages[pipeline.index("masks")]))
    return int(rec["lost_from"]) if same and isinstance(rec.get("lost_from"), int) else None


def _end_at_scene_cut(source, cache: StageCache, warnings: list[str]):
    """``source`` up to its first scene cut (with a warning), else ``source``.

    The cuts of a recording are cached beside its stage entries (``episodes/<ep>/scene_cuts.json``, keyed by
    the recording's fingerprint), so a resumed or cached run does not decode it again for the check.
    """
    from flowkit.io.cuts import scene_cuts
    from flowkit.io.source import TruncatedSource

    fp = source.fingerprint()
    path = cache.root / "episodes" / source.spec.name / "scene_cuts.json"
    found = None
    if path.exists():
        try:
            rec = json.loads(path.read_text())
            found = rec["cuts"] if rec.get("fingerprint") == fp else None
        except (OSError, ValueError, KeyError, TypeError):
            found = None
    if found is None:
        found = [vars(c) for c in scene_cuts(f.left for f in source.frames())]
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(path, json.dumps({"fingerprint": fp, "cuts": found}, indent=1) + "\n")
    if not found:
        return source
    cut = found[0]
    t = int(cut["frame"])
    more = f"; {len(found) - 1} more cut(s) after it" if len(found) > 1 else ""
    warnings.append(
        f"scene cut at frame {t} of {source.spec.path} (the left image changes abruptly: correlation "
        f"{cut['correlation']:.2f}, colour-histogram distance {cut['histogram_distance']:.2f}){more}: the episode "
        f"ends at frame {t - 1} ({t} of {len(source)} frames extracted) so that its queries are not tracked into "
        "another scene. To keep the rest, split the recording at the cut and give the new part its own "
        "prompts.json; --scene-cuts off disables the check")
    if t < 2:
        raise InputError(f"episode {source.spec.name}: {source.spec.path} cuts to another scene at frame {t}, "
                         "leaving fewer than 2 frames; split the recording there (or --scene-cuts off)")
    return TruncatedSource(source, t)


def _write_episode_record(cache: StageCache, spec, source, calib, opts: ExtractOptions, ctx) -> None:
    """``episodes/<ep>/episode.json``: where the recording is, so inspect can re-decode its frames."""
    d = cache.root / "episodes" / spec.name
    d.mkdir(parents=True, exist_ok=True)
    rec = {"episode": spec.name, "path": str(Path(spec.path).absolute()), "kind": spec.kind,
           "files": [str(Path(f).absolute()) for f in spec.files], "num_frames": ctx.num_frames, "fps": ctx.fps,
           "image_size": list(ctx.image_size), "calibration": calib.to_dict(), "calibration_source": calib.source,
           "left_topic": opts.left_topic, "right_topic": opts.right_topic, "meta": ctx.meta,
           # how the eyes were paired (stamped sources), so that re-reading the frames pairs them the same way
           "stamp_tolerance_s": opts.stamp_tolerance_s, "stamp_offset_s": getattr(source, "stamp_offset_s", None)}
    _atomic_write_text(d / "episode.json", json.dumps(rec, indent=1, sort_keys=True, default=str) + "\n")


def _compute_stage(spec_stage, ctx, cache: StageCache, entries: dict[str, CacheEntry], reads: list[str],
                   feeder: _FrameFeeder, key: str, input_keys: dict[str, str],
                   progress: Callable[[int, int], None] | None) -> tuple[CacheEntry, StageOutput]:
    stage = spec_stage.build()
    inputs = {n: entries[n].load_all() for n in reads if n in entries}
    writer = cache.writer(ctx.episode, spec_stage.name)
    try:
        per_frame_names: list[str] = []
        if isinstance(stage, FrameStage):
            per_frame = {}
            for n in reads:
                if n in entries:
                    for a in entries[n].manifest.get("per_frame", []):
                        per_frame[f"{n}.{a}"] = inputs[n][a]
            frames = feeder.frames(per_frame, want_images=stage.reads_frames())
            outs: dict[str, np.ndarray] = {}
            T = ctx.num_frames
            t = -1
            for t, item in enumerate(stage.process_frames(ctx, inputs, frames)):
                if t >= T:
                    raise StageError(f"yielded more than {T} frames", episode=ctx.episode, stage=spec_stage.name)
                if t == 0:
                    for name, arr in item.items():
                        arr = np.asarray(arr)
                        outs[name] = writer.open_frames(name, T, arr.shape, arr.dtype)
                        per_frame_names.append(name)
                elif set(item) != set(outs):
                    raise StageError(f"frame {t} returned arrays {sorted(item)} but frame 0 returned "
                                     f"{sorted(outs)}", episode=ctx.episode, stage=spec_stage.name)
                for name, arr in item.items():
                    outs[name][t] = arr
                if progress is not None and (t % 5 == 0 or t == T - 1):
                    progress(t + 1, T)
            if t + 1 != T:
                raise StageError(f"yielded {t + 1} frames for a {T}-frame episode", episode=ctx.episode,
                                 stage=spec_stage.name)
            extra, out = stage.finalize(ctx)
            for name, arr in extra.items():
                writer.put(name, np.asarray(arr))
        elif isinstance(stage, EpisodeStage):
            arrays, out = stage.process(ctx, inputs)
            for name, arr in arrays.items():
                writer.put(name, np.asarray(arr))
            if progress is not None:
                progress(ctx.num_frames, ctx.num_frames)
        else:  # pragma: no cover - contract violation
            raise TypeError(f"{type(stage).__name__} is neither a FrameStage nor an EpisodeStage")
        manifest = {
            "episode": ctx.episode, "stage": spec_stage.name, "impl": spec_stage.impl,
            "stage_version": stage.version, "key": key, "config": spec_stage.config.to_dict(),
            "inputs": input_keys, "num_frames": ctx.num_frames, "per_frame": per_frame_names,
            "meta": out.meta, "warnings": list(out.warnings),
        }
        entry = writer.commit(manifest)
    except BaseException:
        writer.abort()
        raise
    return entry, out


# ------------------------------------------------------------------------------------------ many episodes


WATCHDOG_PERIOD_S = 0.5
"""How often a worker checks that its parent is still alive where ``PR_SET_PDEATHSIG`` is unavailable."""


def die_with_parent(parent_pid: int) -> None:
    """Make this (worker) process end when ``parent_pid`` ends, even by ``kill -9``.

    On Linux the kernel sends SIGKILL at the parent's death (``prctl(PR_SET_PDEATHSIG)``); elsewhere, and
    as a second guard, a daemon thread polls :func:`os.getppid` every ``WATCHDOG_PERIOD_S`` seconds. A
    worker holds nothing worth saving: cache entries are written to temporary names and renamed, so a
    killed worker leaves only temporaries the next run ignores. Without this, a killed ``flowkit extract``
    left 2-4 workers (up to 838 MB) computing for minutes.
    """
    import signal

    if os.getppid() != parent_pid:  # the parent died before we got here
        os._exit(1)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError, TypeError):  # not Linux: the watchdog alone
        pass
    if os.getppid() != parent_pid:  # died between the first check and prctl
        os._exit(1)

    def watchdog() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WATCHDOG_PERIOD_S)
        os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))

    threading.Thread(target=watchdog, name="flowkit-parent-watchdog", daemon=True).start()


def _worker_init(threads: int, parent_pid: int | None = None) -> None:
    """Give each process ``threads`` threads for OpenCV and for OpenMP (open3d), so that
    ``--workers N`` processes share the cores instead of oversubscribing them; with ``parent_pid``, end
    the process when that parent ends (:func:`die_with_parent`)."""
    if parent_pid is not None:
        die_with_parent(parent_pid)
    # OpenMP reads this when open3d first loads it; spawned workers have not loaded it yet.
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    try:
        import cv2

        cv2.setNumThreads(threads)
    except Exception:  # pragma: no cover
        pass


def _run_in_worker(spec, pipeline_dict, opts: ExtractOptions, queue) -> EpisodeResult:
    from flowkit.etl.pipeline import pipeline_from_dict

    pipeline = pipeline_from_dict(pipeline_dict["raw"], source=pipeline_dict["source"])

    def progress(ep, stage, done, total):
        queue.put((ep, stage, done, total))

    return run_episode(spec, pipeline, opts, progress)


def extract(opts: ExtractOptions, *, progress: Any = None) -> ExtractReport:
    """Run ``flowkit extract``: every stage of the pipeline on every episode under ``opts.input``.

    ``progress`` is an object with ``start(episodes, stages)``, ``update(episode, stage, done, total)``
    and ``episode_done(result)`` (the CLI passes rich progress bars); None runs quietly. Failing episodes
    are reported in the result and do not stop the others.
    """
    from flowkit.io import scan_episodes

    pipeline = load_pipeline(opts.pipeline, opts.overrides)
    for name in (opts.until, opts.from_stage):
        if name:
            pipeline.index(name)
    specs, skipped = scan_episodes(Path(opts.input))
    cache_dir = opts.cache_dir
    out = Path(opts.out)
    if out.exists() and out.resolve() == cache_dir.resolve():
        raise ConfigError("--cache must differ from --out: the dataset and the stage cache live apart")
    if opts.write_dataset and _pipeline_makes_dataset(pipeline, opts):
        # before any stage runs: an --out the writer would refuse fails now, not after the extraction
        from flowkit.dataset.writer import check_output_root

        check_output_root(out)
    try:
        return _extract(opts, pipeline, specs, skipped, cache_dir, out, progress)
    except OSError as exc:  # the stage cache or the dataset folder cannot be written (read-only, full)
        where, what = (out, "the dataset") if _in_dataset(exc.filename, out, cache_dir) else (cache_dir, "the stage cache")
        raise InputError(os_error_message(exc, where, what)) from exc


def _in_dataset(filename: Any, out: Path, cache_dir: Path) -> bool:
    """True when ``filename`` is in the dataset folder ``out`` or its ``.staging``/``.previous`` siblings."""
    if not filename:
        return False
    f, o, c = Path(os.path.abspath(filename)), Path(out).absolute(), Path(cache_dir).absolute()
    if f == c or c in f.parents:
        return False
    return any(p.parent == o.parent and p.name.startswith(o.name) for p in (f, *f.parents))


def _extract(opts: ExtractOptions, pipeline: Pipeline, specs, skipped, cache_dir: Path, out: Path,
             progress: Any) -> ExtractReport:
    results: list[EpisodeResult] = []
    with RunLock(cache_dir / ".lock", f"stage cache {cache_dir}"):
        (cache_dir / "episodes").mkdir(parents=True, exist_ok=True)
        resolved = pipeline.resolved()
        _atomic_write_text(cache_dir / "pipeline.resolved.json", json.dumps(resolved, indent=1, sort_keys=True) + "\n")
        if progress is not None:
            progress.start([s.name for s in specs], pipeline.stage_names[: (pipeline.index(opts.until) + 1)
                                                                         if opts.until else None])
        write = opts.write_dataset and _pipeline_makes_dataset(pipeline, opts)
        writer = _OverlappedWriter(pipeline, opts, specs, cache_dir) if write and opts.overlap_write and len(specs) > 1 else None
        if opts.executor == "local" and writer is None and (opts.workers == 1 or len(specs) == 1):
            _worker_init(opts.threads or os.cpu_count() or 1)
            for spec in specs:
                cb = (lambda ep, st, d, n: progress.update(ep, st, d, n)) if progress is not None else None
                res = run_episode(spec, pipeline, opts, cb)
                results.append(res)
                if progress is not None:
                    progress.episode_done(res)
        else:
            if writer is not None:
                writer.start()
            try:
                run_many = _extract_parallel
                if opts.executor == "ray":
                    from flowkit.etl.executors import extract_ray as run_many
                results = run_many(specs, pipeline, opts, progress,
                                   on_result=writer.episode_done if writer is not None else None)
            except BaseException:
                if writer is not None:
                    writer.abandon()
                raise
        report = ExtractReport(episodes=_with_skipped(results, skipped), cache_dir=cache_dir, out=out,
                               pipeline=resolved)
        if opts.rerun_save is not None or opts.rerun_spawn:
            from flowkit.viz.cache import log_extraction

            report.rerun_path = log_extraction(report, save=opts.rerun_save, spawn=opts.rerun_spawn)
        t_tail = time.perf_counter()
        try:
            if writer is not None:
                report.dataset = writer.finish()
            elif write:
                from flowkit.dataset.from_cache import write_dataset_from_cache

                report.dataset = write_dataset_from_cache(report, pipeline, opts, specs)
        except OSError as exc:  # read-only or full --out: name it (the episodes stay cached)
            if exc.filename and not _in_dataset(exc.filename, out, cache_dir):
                raise
            raise InputError(os_error_message(exc, out, "the dataset")) from exc
        report.dataset_tail_s = time.perf_counter() - t_tail if write else 0.0
        for e in report.episodes:  # shown with the episode's warnings: the first encoding lost frames
            if e.episode in getattr(report.dataset, "reencoded", ()):
                e.warnings.append("dataset: the video encoder dropped frame(s); the episode was encoded "
                                  "again without streaming encoding and checked")
    return report


def _with_skipped(results: list[EpisodeResult], skipped) -> list[EpisodeResult]:
    """``results`` with a failed result for each entry discovery skipped (an empty episode folder, empty
    ``left/`` and ``right/``), in natural name order: reported, never silently dropped."""
    from flowkit.io.paths import natural_key

    failed = [EpisodeResult(episode=s.name, path=str(s.path), ok=False, error=s.reason) for s in skipped]
    if not failed:
        return results
    return sorted([*results, *failed], key=lambda r: natural_key(r.episode))


def _pipeline_makes_dataset(pipeline: Pipeline, opts: ExtractOptions) -> bool:
    needed = {"pointclouds", "contact", "splines", "tools", "lift3d"}
    if not needed <= set(pipeline.stage_names):
        return False
    if opts.until and pipeline.index(opts.until) < max(pipeline.index(n) for n in needed):
        return False
    try:
        import flowkit.dataset.from_cache  # noqa: F401
    except ModuleNotFoundError:
        return False
    return True


class _OverlappedWriter:
    """Writes finished episodes into the LeRobot dataset from a thread while later ones extract.

    Episodes reach the writer in input order (a result that finishes early waits for the ones before it),
    so the dataset equals the one written after the last episode. The writer reads each episode's arrays
    from the stage cache, which its worker process completed before reporting. An error in the writer is
    raised by :meth:`finish`, after the extraction itself has ended.
    """

    def __init__(self, pipeline: Pipeline, opts: ExtractOptions, specs, cache_dir: Path):
        self._args = (cache_dir, pipeline, opts, specs)
        self._order = [s.name for s in specs]
        self._finished: dict[str, EpisodeResult] = {}
        self._next = 0
        self._queue: queue.Queue = queue.Queue()
        self._result: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="flowkit-dataset-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def episode_done(self, res: EpisodeResult) -> None:
        """Hand over one finished episode (any order; called from the main thread)."""
        self._finished[res.episode] = res
        while self._next < len(self._order) and self._order[self._next] in self._finished:
            self._queue.put(self._finished.pop(self._order[self._next]))
            self._next += 1

    def _results(self) -> Iterator[EpisodeResult]:
        while (res := self._queue.get()) is not None:
            yield res

    def _run(self) -> None:
        from flowkit.dataset.from_cache import write_dataset_from_results

        try:
            self._result = write_dataset_from_results(self._results(), *self._args)
        except BaseException as exc:  # re-raised in finish()
            self._error = exc
            while self._queue.get() is not None:  # let the extraction go on; its results are cached
                pass

    def finish(self) -> Any:
        """Wait for the writer; its :class:`~flowkit.dataset.WriteResult` (None: nothing to write)."""
        self.abandon()
        if self._error is not None:
            raise self._error
        return self._result

    def abandon(self) -> None:
        """No more episodes: let the writer commit what it has and wait for it (also when the extraction
        failed; its commits stay loadable)."""
        self._queue.put(None)
        self._thread.join()


def _extract_parallel(specs, pipeline: Pipeline, opts: ExtractOptions, progress,
                      on_result: Callable[[EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    ctx = mp.get_context("spawn")
    threads = opts.threads or max(1, (os.cpu_count() or 1) // opts.workers)
    raw = {"raw": _pipeline_raw(pipeline), "source": pipeline.source}
    results: list[EpisodeResult] = []
    with _manager(ctx) as manager:
        queue = manager.Queue()
        with worker_pool(opts.workers, threads, ctx) as pool:
            futures = {pool.submit(_run_in_worker, s, raw, opts, queue): s for s in specs}
            pending = set(futures)
            while pending:
                while not queue.empty():
                    ep, st, d, n = queue.get()
                    if progress is not None:
                        progress.update(ep, st, d, n)
                done = [f for f in pending if f.done()]
                for f in done:
                    pending.discard(f)
                    spec = futures[f]
                    try:
                        res = f.result()
                    except Exception as exc:  # a worker died (e.g. killed)
                        res = EpisodeResult(episode=spec.name, path=str(spec.path), ok=False,
                                            error=f"worker process failed: {type(exc).__name__}: {exc}")
                    results.append(res)
                    if progress is not None:
                        progress.episode_done(res)
                    if on_result is not None:
                        on_result(res)
                if pending:
                    time.sleep(0.05)
    order = {s.name: i for i, s in enumerate(specs)}
    results.sort(key=lambda r: order[r.episode])
    return results


def worker_pool(workers: int, threads: int, ctx: Any = None) -> ProcessPoolExecutor:
    """The extraction's process pool: ``workers`` spawned processes of ``threads`` threads each, which
    end when this process ends (:func:`die_with_parent`)."""
    ctx = ctx if ctx is not None else mp.get_context("spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                               initargs=(threads, os.getpid()))


def _manager(ctx: Any):
    """A started multiprocessing manager (the progress queue's server) that also ends with this process."""
    from multiprocessing.managers import SyncManager

    manager = SyncManager(ctx=ctx)
    manager.start(die_with_parent, (os.getpid(),))
    return manager


def _pipeline_raw(pipeline: Pipeline) -> dict[str, Any]:
    return {"name": pipeline.name, "dataset": pipeline.dataset,
            "pixel_scale": {"reference_width_px": pipeline.reference_width_px},
            "stages": {s.name: {"impl": s.impl, "config": s.config.to_dict()} for s in pipeline.stages}}


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def resume_command(opts: ExtractOptions) -> str:
    """The command that resumes this extraction (printed on failure): the user's own options, shell-quoted.

    Every option that changes what is computed or written is repeated as given (``--from`` and
    ``--force`` too: a failed episode still needs them), since the stage cache makes the episodes that
    succeeded cost nothing the second time. ``--workers`` appears only when it differs from the CLI's
    default (:func:`default_workers`), so a user who never gave it does not see it. The viewer
    options (``--rerun``, ``--save``) are left out: resuming writes no recording.
    """
    import shlex

    parts = ["flowkit", "extract", str(opts.input), "--out", str(opts.out)]

    def add(flag: str, value: Any, default: Any = None) -> None:
        if value != default:
            parts.extend([flag] if value is True else [flag, str(value)])

    add("--cache", opts.cache)
    add("--pipeline", str(opts.pipeline), "default")
    for o in opts.overrides:
        parts += ["--set", o]
    add("--until", opts.until)
    add("--from", opts.from_stage)
    add("--force", opts.force, False)
    add("--workers", opts.workers, default_workers())
    add("--threads", opts.threads)
    add("--frame-memory-mb", opts.frame_memory_mb, 1024)
    add("--calibration", opts.calibration)
    if opts.calibration_crop is not None:
        parts += ["--calibration-crop", ",".join(str(v) for v in opts.calibration_crop)]
    add("--calibration-scale", opts.calibration_scale)
    add("--left-topic", opts.left_topic)
    add("--right-topic", opts.right_topic)
    add("--stamp-tolerance", opts.stamp_tolerance_s)
    add("--stamp-offset", opts.stamp_offset_s)
    add("--task", opts.task)
    add("--verify", opts.verify, "full")
    add("--scene-cuts", opts.scene_cuts, "end")
    add("--executor", opts.executor, "local")
    add("--address", opts.ray_address)
    if not opts.write_dataset:
        parts.append("--no-dataset")
    if not opts.overlap_write:
        parts.append("--no-overlap-write")
    return shlex.join(parts)
