"""Record scripted demonstrations to disk: one folder per episode in the layout ``flowkit extract`` reads.

``OUT/<task>_<robot>_<seed:05d>/``: ``left.mp4`` + ``right.mp4`` (or ``stereo.mcap``), ``calibration.json``,
``meta.json``, ``prompts.json`` and ``gt/`` (ground truth that extraction never reads; see docs/sim.md and
schemas/gt.schema.json).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from flowkit.errors import ConfigError
from flowkit.geometry.fps import farthest_point_sampling
from flowkit.sim.camera import VIEWPOINTS, CameraMotion, StereoCameraConfig
from flowkit.sim.episode import EpisodeConfig, EpisodeData, run_episode

PROMPTS_FORMAT = "flowkit.prompts"
PROMPTS_VERSION = 1
#: Object prompt points clicked by the simulated annotator on frame 0.
NUM_PROMPT_POINTS = 5


@dataclass(frozen=True, kw_only=True)
class RecordConfig:
    """``flowkit sim record`` options."""

    task: str
    """Registered task name (``flowkit.sim.tasks.available_tasks()``)."""
    robot: str = "dvrk"
    """Registered robot name (``flowkit.robots.available_robots()``)."""
    episodes: int = 100
    """Number of episodes; seeds ``seed, seed + 1, ...``."""
    out: Path = Path("videos")
    """Output folder; one sub-folder per episode."""
    seed: int = 0
    """First seed."""
    resolution: tuple[int, int] = (640, 480)
    """(width, height) of each eye, pixels."""
    format: Literal["mp4", "mcap"] = "mp4"
    """``mp4``: left.mp4 + right.mp4; ``mcap``: stereo.mcap with image and CameraInfo topics."""
    workers: int = 1
    """Parallel episode processes."""
    fps: float = 15.0
    """Recorded frames per simulated second."""
    viewpoint: str = "default"
    """Named endoscope viewpoint (``default``, ``similar``, ``extreme``)."""
    randomize_camera: bool = True
    """Jitter the viewpoint per seed."""
    baseline_m: float = 0.005
    """Stereo baseline, metres."""
    expert_mode: str = "success"
    """Scripted expert behaviour ('success' or a deliberate failure, see EpisodeConfig)."""
    max_frames: int | None = None
    """Cap on frames per episode (tests)."""
    final_rest_s: float = 0.0
    """Seconds of motionless rest recorded after the expert's script (``EpisodeConfig.final_rest_s``)."""
    save_depth: bool = True
    """Store ``depth_left_m`` (float16) in ``gt/masks.npz``."""
    camera_motion: CameraMotion | None = None
    """A smoothly moving endoscope (``--camera-motion MM,DEG``); its true poses go to
    ``gt/camera_pose_world.npy``. None (default): a still endoscope, recordings as before."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"RecordConfig.episodes = {self.episodes!r}; give >= 1 (--episodes)")
        if self.workers < 1:
            raise ConfigError(f"RecordConfig.workers = {self.workers!r}; give >= 1 (--workers)")
        if self.format not in ("mp4", "mcap"):
            raise ConfigError(f"RecordConfig.format = {self.format!r}; choose mp4 or mcap (--format)")
        w, h = self.resolution
        if w % 2 or h % 2:
            raise ConfigError(f"RecordConfig.resolution = {w}x{h}; H.264 needs even sizes (--resolution)")
        if self.viewpoint not in VIEWPOINTS:
            raise ConfigError(f"RecordConfig.viewpoint = {self.viewpoint!r}; choose one of {sorted(VIEWPOINTS)}")
        object.__setattr__(self, "out", Path(self.out))

    def episode_config(self, seed: int) -> EpisodeConfig:
        """The :class:`EpisodeConfig` of the episode with ``seed``."""
        w, h = self.resolution
        return EpisodeConfig(
            task=self.task, robot=self.robot, seed=seed,
            camera=StereoCameraConfig(width=w, height=h, baseline_m=self.baseline_m),
            viewpoint=self.viewpoint, randomize_camera=self.randomize_camera, fps=self.fps,
            expert_mode=self.expert_mode, max_frames=self.max_frames, record_depth=True,
            final_rest_s=self.final_rest_s,
            camera_motion=self.camera_motion,
        )


@dataclass(frozen=True, kw_only=True)
class EpisodeResult:
    """Summary of one recorded episode."""

    path: Path
    task: str
    robot: str
    seed: int
    success: bool
    reason: str
    num_frames: int
    wall_s: float
    max_node_speed_m_s: float = 0.0


def episode_dirname(task: str, robot: str, seed: int) -> str:
    """``<task>_<robot>_<seed:05d>``."""
    return f"{task}_{robot}_{seed:05d}"


@dataclass(frozen=True, kw_only=True)
class RecordProgress:
    """One report of :func:`record` to its ``progress`` callback.

    ``episode``: the episode's folder name (:func:`episode_dirname`), seed ``seed``. ``stage``:
    ``"simulating"`` (``frames`` recorded so far, reported between the expert's motion segments),
    ``"writing"`` (videos, calibration, prompts and gt/ of ``frames`` frames) or ``"done"``.
    ``max_frames``: the frame cap (``RecordConfig.max_frames``), None when the expert's script decides.
    ``episodes_done`` of ``episodes_total`` episodes are finished, counting this one when ``stage`` is
    ``"done"``. Within one episode ``frames`` never decreases; ``episodes_done`` never decreases.
    """

    episode: str
    seed: int
    stage: Literal["simulating", "writing", "done"]
    frames: int
    max_frames: int | None
    episodes_done: int
    episodes_total: int


ProgressCallback = Callable[[RecordProgress], None]


def record(cfg: RecordConfig, *, progress: ProgressCallback | None = None) -> list[EpisodeResult]:
    """Simulate and write ``cfg.episodes`` episodes (in ``cfg.workers`` processes); results in seed order.

    Seeds are deterministic: the episode with seed ``s`` is the same whatever the worker count.
    ``progress`` (e.g. the CLI's rich bars, :func:`flowkit.cli.progress.rich_record_progress`) receives a
    :class:`RecordProgress` per expert segment and per episode stage, from this process also when
    ``cfg.workers > 1`` (the workers send theirs through a queue); the library itself prints nothing.
    """
    seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    cfg.out.mkdir(parents=True, exist_ok=True)
    counter = _EpisodeCounter(len(seeds), progress)
    if cfg.workers == 1 or len(seeds) == 1:
        report = counter.report if progress is not None else None
        return [_record_one(cfg, s, report=report) for s in seeds]
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx) as ex:
        if progress is None:
            return list(ex.map(_record_one, [cfg] * len(seeds), seeds))
        with ctx.Manager() as manager:
            queue = manager.Queue()
            futures = [ex.submit(_record_one, cfg, s, report=_QueueReport(queue)) for s in seeds]
            pending = set(futures)
            while pending:
                _, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(queue, counter)
            _drain(queue, counter)
            return [f.result() for f in futures]


class _EpisodeCounter:
    """Counts finished episodes and forwards ``(seed, stage, frames, max_frames)`` reports as :class:`RecordProgress`."""

    def __init__(self, total: int, progress: ProgressCallback | None):
        self.total, self.done, self.progress = total, 0, progress

    def report(self, seed: int, stage: str, frames: int, max_frames: int | None, episode: str) -> None:
        if stage == "done":
            self.done += 1
        if self.progress is not None:
            self.progress(RecordProgress(episode=episode, seed=seed, stage=stage, frames=frames,
                                         max_frames=max_frames, episodes_done=self.done, episodes_total=self.total))


class _QueueReport:
    """A picklable report function for worker processes: puts the report on a manager queue."""

    def __init__(self, queue):
        self.queue = queue

    def __call__(self, *args) -> None:
        self.queue.put(args)


def _drain(queue, counter: _EpisodeCounter) -> None:
    import queue as queue_mod

    while True:
        try:
            counter.report(*queue.get_nowait())
        except queue_mod.Empty:
            return


def _reporting_expert(task_name: str, report: Callable[[int], None], rest_s: float = 0.0):
    """The task's scripted expert as a ``run_episode`` driver that reports the frames recorded so far before
    each motion segment (the same segments in the same order: the episode is unchanged)."""
    from flowkit.sim.episode import expert_segments
    from flowkit.sim.tasks.base import get_task

    task = get_task(task_name)

    def driver(ctx):
        for seg in expert_segments(task, ctx, rest_s):
            report(len(ctx.object_history_world_m))
            yield seg
        report(len(ctx.object_history_world_m))

    return driver


def _record_one(cfg: RecordConfig, seed: int, report=None) -> EpisodeResult:
    t0 = time.perf_counter()
    name = episode_dirname(cfg.task, cfg.robot, seed)
    say = report if report is not None else (lambda *args: None)
    say(seed, "simulating", 0, cfg.max_frames, name)
    driver = None if report is None else _reporting_expert(
        cfg.task, lambda frames: say(seed, "simulating", frames, cfg.max_frames, name), cfg.final_rest_s)
    data = run_episode(cfg.episode_config(seed), driver=driver)
    say(seed, "writing", data.num_frames, cfg.max_frames, name)
    path = write_episode(data, cfg.out / name, fmt=cfg.format, save_depth=cfg.save_depth)
    say(seed, "done", data.num_frames, cfg.max_frames, name)
    return EpisodeResult(
        path=path, task=cfg.task, robot=cfg.robot, seed=seed, success=data.outcome.success,
        reason=data.outcome.reason, num_frames=data.num_frames, wall_s=time.perf_counter() - t0,
        max_node_speed_m_s=data.max_node_speed_m_s,
    )


# --- prompts --------------------------------------------------------------------------------------------


def annotate_prompts(data: EpisodeData, *, num_points: int = NUM_PROMPT_POINTS, seed: int = 0) -> dict:
    """The simulated annotator's clicks on frame 0, in raw left-image pixels (``schemas/prompts.schema.json``).

    Object points are spread over the interior of the visible object mask (eroded so a click never lands
    on the boundary); tools are the jaw tips and jaw base of every arm whose jaw projects into the image.
    """
    mask = data.masks_object[0].astype(np.uint8)
    if mask.sum() == 0:
        raise ConfigError(f"episode {data.config.task} seed {data.config.seed}: object not visible in frame 0; "
                          "choose another viewpoint (RecordConfig.viewpoint)")
    ys, xs = np.nonzero(mask)
    box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
    inner = mask
    for r in (3, 2, 1):
        er = cv2.erode(mask, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        if er.sum() >= num_points:
            inner = er
            break
    iy, ix = np.nonzero(inner)
    cand = np.stack([ix, iy], axis=1).astype(np.float64)
    rng = np.random.default_rng(seed)
    # Farthest-point sampling from a random start: clicks spread over the object.
    chosen = farthest_point_sampling(cand, num_points, start_index=int(rng.integers(len(cand))))
    points = [[int(cand[k, 0]), int(cand[k, 1])] for k in chosen]
    H, W = mask.shape
    tools = []
    for k, name in enumerate(data.arm_names):
        uv, z = data.rig.project(data.jaw_points_world_m[0, k].astype(np.float64))
        if np.all(z > 0) and np.all((uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)):
            r = lambda q: [round(float(q[0]), 2), round(float(q[1]), 2)]
            tools.append({"name": name, "jaw_tips": [r(uv[0]), r(uv[1])], "jaw_base": r(uv[2])})
    return {"format": PROMPTS_FORMAT, "version": PROMPTS_VERSION, "frame": 0,
            "object": {"points": points, "box": box}, "tools": tools}


# --- writing --------------------------------------------------------------------------------------------


def _write_json(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _save_npy(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npy")
    np.save(tmp, arr)
    os.replace(tmp, path)


def write_videos(folder: Path, data: EpisodeData, fmt: str) -> list[str]:
    """Write the stereo images as left.mp4/right.mp4 or stereo.mcap; returns the file names."""
    if fmt == "mp4":
        from flowkit.io.writers import write_video

        write_video(folder / "left.mp4", data.rgb_left, data.config.fps)
        write_video(folder / "right.mp4", data.rgb_right, data.config.fps)
        return ["left.mp4", "right.mp4"]
    from flowkit.calib.ros import CameraInfoFields
    from flowkit.io.mcap import write_stereo_mcap

    c = data.rig.config
    K = data.rig.K
    fx = K[0, 0]
    P_l = np.hstack([K, np.zeros((3, 1))])
    P_r = P_l.copy()
    P_r[0, 3] = -fx * c.baseline_m
    infos = [CameraInfoFields(width=c.width, height=c.height, K=K, D=np.zeros(5), R=np.eye(3), P=P, frame_id=f,
                              source="flowkit.sim") for P, f in ((P_l, "left"), (P_r, "right"))]
    frames = ((i / data.config.fps, data.rgb_left[i], data.rgb_right[i]) for i in range(data.num_frames))
    write_stereo_mcap(folder / "stereo.mcap", frames, left_info=infos[0], right_info=infos[1], compressed=True)
    return ["stereo.mcap"]


def write_episode(data: EpisodeData, folder: Path, *, fmt: str = "mp4", save_depth: bool = True) -> Path:
    """Write one episode folder (videos, calibration, meta, prompts, gt/); returns the folder."""
    if data.rgb_left is None:
        raise ConfigError(f"episode {data.config.task} seed {data.config.seed} was run with "
                          "EpisodeConfig.render_frames=False: it has no images to write")
    folder = Path(folder)
    gt = folder / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    files = write_videos(folder, data, fmt)
    data.rig.calibration().save(folder / "calibration.json")
    cfg = data.config
    _write_json(folder / "meta.json", {
        "task": data.task_description, "task_name": cfg.task, "robot": cfg.robot, "seed": cfg.seed,
        "fps": cfg.fps, "num_frames": data.num_frames, "viewpoint": cfg.viewpoint,
        "image_size": [cfg.camera.width, cfg.camera.height], "baseline_m": cfg.camera.baseline_m,
        "arms": list(data.arm_names), "active_arms": list(data.active_arms), "files": files,
        "generator": "flowkit.sim", "expert_mode": cfg.expert_mode,
        "final_rest_s": cfg.final_rest_s,
        **({"camera_motion": dataclasses.asdict(cfg.camera_motion)} if cfg.camera_motion is not None else {}),
    })
    _write_json(folder / "prompts.json", annotate_prompts(data, seed=cfg.seed))
    _save_npy(gt / "tracks_world_m.npy", data.tracks_world_m.astype(np.float32))
    _save_npy(gt / "track_visible.npy", data.track_visible.astype(bool))
    _save_npy(gt / "contact.npy", data.contact.astype(bool))
    _save_npy(gt / "jaw_closed.npy", data.jaw_closed.astype(bool))
    _save_npy(gt / "jaw_points_world_m.npy", data.jaw_points_world_m.astype(np.float32))
    _save_npy(gt / "robot_joints.npy", data.robot_joints.astype(np.float32))
    _save_npy(gt / "ee_pose_world.npy", data.ee_pose_world.astype(np.float32))
    _save_npy(gt / "jaw_angle_rad.npy", data.jaw_angle_rad.astype(np.float32))
    if data.camera_pose_world is not None:  # a moving endoscope only: still recordings stay byte-identical
        _save_npy(gt / "camera_pose_world.npy", data.camera_pose_world.astype(np.float64))
    arrays = {"masks_object": data.masks_object, "masks_tools": data.masks_tools}
    if save_depth and data.depth_left_m is not None:
        arrays["depth_left_m"] = data.depth_left_m.astype(np.float16)
    tmp = gt / ".masks.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, gt / "masks.npz")
    _write_json(gt / "phases.json", {"phases": data.phases})
    _write_json(gt / "joint_names.json", {n: j for n, j in zip(data.arm_names, data.joint_names)})
    _write_json(gt / "outcome.json", {
        "success": bool(data.outcome.success), "reason": data.outcome.reason,
        "grasp_point_world_m": {n: data.grasp_points_world_m[n] for n in data.arm_names},
        "max_node_speed_m_s": data.max_node_speed_m_s,
    })
    return folder


def view(task: str, robot: str = "dvrk", *, seed: int = 0, resolution: tuple[int, int] = (640, 480),
         viewpoint: str = "default", rerun: bool = False) -> EpisodeData:
    """A one-frame snapshot of a task scene (frame 0 of the episode with ``seed``); logs it to rerun when
    ``rerun=True`` (via :mod:`flowkit.viz.sim`)."""
    cfg = RecordConfig(task=task, robot=robot, episodes=1, seed=seed, resolution=resolution,
                       viewpoint=viewpoint, max_frames=1)
    data = run_episode(cfg.episode_config(seed))
    if rerun:
        from flowkit.viz.sim import log_sim_snapshot

        log_sim_snapshot(data, prompts=annotate_prompts(data, seed=seed))
    return data


def results_table(results: list[EpisodeResult]) -> dict:
    """Success counts of a list of results, by task and robot."""
    out: dict = {}
    for r in results:
        k = f"{r.task}/{r.robot}"
        s = out.setdefault(k, {"success": 0, "episodes": 0})
        s["episodes"] += 1
        s["success"] += int(r.success)
    return out


__all__ = [
    "EpisodeResult",
    "RecordConfig",
    "RecordProgress",
    "annotate_prompts",
    "episode_dirname",
    "record",
    "results_table",
    "view",
    "write_episode",
]
