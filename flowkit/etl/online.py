"""Online perception: the extraction pipeline driven frame by frame, for the deploy loop.

At deploy time the generator needs ``P_{t-1}``, ``P_t`` and ``Q_t`` (paper Sec. III-A) from the live stereo
endoscope. :class:`OnlinePerception` builds them with the *same stage implementations* that
``flowkit extract`` runs (one pipeline, two drivers): the offline episode runner
(:mod:`flowkit.etl.runner`) runs each stage over the whole episode before the next; this driver runs every
causal stage on one frame before the next frame arrives. Neither copies perception code.

How each kind of stage is driven (docs/extraction.md, "Offline and online"):

- a :class:`~flowkit.etl.stage.FrameStage` (rectify, masks, disparity, depth, tracks2d, pointclouds) is a
  generator over a stream of frames, with its causal state (mask propagation, LK tracks, jaw keypoints)
  in the generator. The runner hands it an iterator over the recording; this driver hands it an iterator
  it pushes one frame into before asking for one output, so the generator and its state live across
  :meth:`OnlinePerception.step` calls. A stage that reads ahead before yielding (``masks: sam2``,
  ``tracks2d: cotracker``: whole-clip models, marked ``causal = False``) is refused.
- an :class:`~flowkit.etl.stage.EpisodeStage` is causal when it has ``frame_core(ctx, inputs, frame0)``:
  an object whose ``arrays`` are the stage's whole-episode outputs fixed by frame 0 and whose
  ``step(frame)`` returns one frame's outputs (``queries: fps``: sampled on frame 0; ``lift3d: stereo``:
  origin from frame 0, then per-frame lifting; ``tools: stereo``: per-frame lifting and the jaw-closure
  hysteresis state). The offline ``process`` loops over frames with the same core.
- any other EpisodeStage needs the whole episode (``splines``: smoothing over all frames; ``contact``:
  the offline contact filter) and is offline only, together with every stage that reads it. One that
  cannot run live at all, or not as configured, says why in ``Stage.online_problem`` (``egomotion:
  recorded``: its poses are a file beside a recording) and the pipeline is refused with that reason and fix.

Frames: the images given to :meth:`OnlinePerception.step` are the raw (unrectified) left and right RGB
frames of the calibration's size; they are rectified with the runner's remap (byte-identical). All 3D
outputs are in the canonical object frame (paper Sec. III-A): the orientation of the calibration's world
frame (``StereoCalibration.T_world_cam``, the left raw camera's pose in the world; identity means the
left camera frame is the world) and its origin at the centroid of the frame-0 object cloud
(``lift3d.origin_world_m``, world frame), exactly as the offline dataset.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, InputError, StageError
from flowkit.etl.context import EpisodeContext
from flowkit.etl.pipeline import SPECIAL_INPUTS, Pipeline, StageSpec, load_pipeline
from flowkit.etl.stage import Arrays, EpisodeStage, FrameStage, Stage

if TYPE_CHECKING:
    from flowkit.calib.stereo import StereoCalibration
    from flowkit.etl.prompts import Prompts

#: Stages whose outputs make an observation; the pipeline must run them online.
REQUIRED_ONLINE = ("lift3d", "pointclouds")


@dataclass
class OnlineObservation:
    """The generator's input at one frame, every 3D quantity in metres in the canonical object frame.

    Values follow the dataset the model was trained on (:func:`flowkit.dataset.writer.episode_frame_arrays`):
    the cloud is the ``pointclouds`` stage's N rows with non-finite rows written as 0, and K is the
    pipeline's ``queries.num_queries`` with missing queries padded (as
    :func:`flowkit.dataset.episode.pad_queries`).
    """

    frame_index: int
    """t, counted from the last :meth:`OnlinePerception.reset` (0: the frame that initialised everything)."""
    cloud_obj_m: np.ndarray
    """(N, 3) float32 P_t (``observation.pointcloud``); rows ``cloud_count:`` repeat the real ones."""
    cloud_prev_obj_m: np.ndarray
    """(N, 3) float32 P_{t-1}; equals ``cloud_obj_m`` at frame 0 (as lerobot's clamped delta index)."""
    queries_obj_m: np.ndarray
    """(K, 3) float32 Q_t: causal 2D tracking + lift; a lost or occluded query keeps its last lifted
    position (0 until it has one, and for padding)."""
    query_visible: np.ndarray
    """(K,) bool v_t^i: tracked at t with valid, consistent depth (lift3d's ``visibility``)."""
    query_valid: np.ndarray
    """(K,) bool: a real query (False for padding, when the frame-0 mask gave fewer than K)."""
    jaw_midpoint_obj_m: np.ndarray
    """(A, 3) float32 p^jaw_t per tool prompt (``tools`` stage); NaN where not located or without tools."""
    jaw_closed: np.ndarray
    """(A,) bool g_t per tool prompt; False without a tools stage."""
    origin_world_m: np.ndarray
    """(3,) float64, world frame: the object frame's origin, fixed at frame 0."""
    T_world_cam: np.ndarray
    """(4, 4) float64: the left (raw) camera's pose in the world (the calibration's); with ``origin_world_m``
    it maps robot poses in the world into the object frame (``p_obj = p_world - origin_world_m``)."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Wall milliseconds of this frame per stage (``rectify`` includes remapping the images), plus
    ``observation`` (assembling this record) and ``total``."""
    cpu_ms: dict[str, float] = field(default_factory=dict)
    """The same, as CPU milliseconds of this process (all its threads): what a stage costs, apart from
    waiting for a core on a loaded machine."""
    cloud_count: int = 0
    """Real (not repeated) points in ``cloud_obj_m`` (``observation.pointcloud_count``)."""
    jaw_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """(A,) bool: the jaw midpoint was located this frame (``observation.toolI.jaw_valid``)."""
    T_world_rect: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) float64: the rectified left camera's pose in the world (where depth and pixels live)."""


class _PushFeed:
    """The frame iterator a FrameStage's generator reads online: holds the one frame pushed into it."""

    def __init__(self, slot: str, impl: str):
        self.slot, self.impl = slot, impl
        self._item: Mapping[str, Any] | None = None
        self.t = 0

    def push(self, item: Mapping[str, Any], t: int) -> None:
        self._item, self.t = item, t

    @property
    def pending(self) -> bool:
        return self._item is not None

    def __iter__(self) -> Iterator[Mapping[str, Any]]:
        return self

    def __next__(self) -> Mapping[str, Any]:
        if self._item is None:
            raise StageError(
                f"{self.slot}: {self.impl} asked for frame {self.t + 1} before yielding frame {self.t}: it is "
                "not causal and cannot run online; use a causal implementation (e.g. masks: classical, "
                "tracks2d: lk) with flowkit.etl.online"
            )
        item, self._item = self._item, None
        return item


@dataclass
class _Online:
    """One online stage: its spec, the instance, what it reads, and its per-session state."""

    spec: StageSpec
    stage: Stage
    reads: list[str]
    feed: _PushFeed | None = None
    gen: Iterator[Arrays] | None = None
    core: Any = None


def _with_counts(pipeline: Pipeline, num_queries: int | None, num_points: int | None) -> Pipeline:
    """``pipeline`` with ``queries.num_queries`` / ``pointclouds.num_points`` set (the trained model's K, N)."""
    changes = {"queries": ("num_queries", num_queries), "pointclouds": ("num_points", num_points)}
    specs = list(pipeline.stages)
    for slot, (fname, value) in changes.items():
        if value is None:
            continue
        if slot not in pipeline.stage_names:
            raise ConfigError(f"OnlinePerception: {fname}={value} given but pipeline {pipeline.name!r} "
                              f"({pipeline.source}) has no {slot} stage; stages: {pipeline.stage_names}")
        i = pipeline.index(slot)
        if not hasattr(specs[i].config, fname):
            raise ConfigError(f"OnlinePerception: {slot}: {specs[i].impl} has no field {fname!r}")
        specs[i] = dataclasses.replace(specs[i], config=specs[i].config.replace(**{fname: int(value)}))
    return dataclasses.replace(pipeline, stages=tuple(specs))


def online_plan(pipeline: Pipeline) -> tuple[list[_Online], list[str]]:
    """Which stages of ``pipeline`` run online (in pipeline order) and which are offline only (whole episode).

    Raises :class:`ConfigError` naming the stage and the fix when the pipeline cannot give observations live
    (a stage that refuses to run live, one configured to read ahead, or lift3d / pointclouds offline only), so a
    caller (``flowkit deploy``) can check a pipeline before any rollout starts."""
    online: list[_Online] = []
    offline: list[str] = []
    names = pipeline.stage_names
    for i, spec in enumerate(pipeline.stages):
        cls = spec.cls
        reads = list(cls.inputs) + [n for n in cls.optional_inputs if n in names[:i]]
        causal = (issubclass(cls, FrameStage) and getattr(cls, "causal", True)) or (
            issubclass(cls, EpisodeStage) and hasattr(cls, "frame_core"))
        stage = spec.build()
        problem = stage.online_problem()
        if problem:  # the stage's own reason and fix (egomotion: recorded; raft batching frames ahead), not the
            # generic "offline only" list of every stage downstream of it
            raise ConfigError(f"{pipeline.source}: stage {spec.name} ({spec.impl}) cannot run online"
                              f"{' as configured' if causal else ''}: {problem} (docs/extraction.md, Offline and "
                              "online)")
        if not causal or any(n in offline for n in reads if n not in SPECIAL_INPUTS):
            offline.append(spec.name)
            continue
        online.append(_Online(spec=spec, stage=stage, reads=reads))
    for name in REQUIRED_ONLINE:
        if name in offline:
            spec = pipeline.stages[pipeline.index(name)]
            raise ConfigError(
                f"{pipeline.source}: stage {name} ({spec.impl}) cannot run online (it, or a stage it reads, "
                f"needs the whole episode: offline only are {offline}); pick causal implementations, e.g. "
                "masks: classical and tracks2d: lk (docs/extraction.md, Offline and online)")
        if name not in names:
            raise ConfigError(f"{pipeline.source}: OnlinePerception needs a {name} stage to build "
                              f"observations; stages: {names}")
    return online, offline


class OnlinePerception:
    """P_{t-1}, P_t, Q_t (and the jaw state) from live stereo frames, one :meth:`step` per frame.

    Args:
        calibration: the :class:`~flowkit.calib.stereo.StereoCalibration` of the rig (as
            :func:`flowkit.calib.loaders.load_calibration` reads a recording's ``calibration.json``).
        prompts: the frame-0 :class:`~flowkit.etl.prompts.Prompts` (raw left-image pixels, as
            ``prompts.json``); they are applied to the first frame after construction or :meth:`reset`.
        pipeline_config: the :class:`~flowkit.etl.pipeline.Pipeline` that ``flowkit extract`` runs
            (:func:`flowkit.etl.pipeline.load_pipeline` with the same ``--set`` overrides).
        num_queries: K, the trained model's query count (overrides ``queries.num_queries``).
        num_points: N, the trained model's cloud size (overrides ``pointclouds.num_points``).
        episode: name used in stage messages.
    """

    def __init__(self, calibration: StereoCalibration, prompts: Prompts, pipeline_config: Pipeline, *,
                 num_queries: int | None = None,
                 num_points: int | None = None, episode: str = "online"):
        from flowkit.calib.rectify import compute_rectification
        from flowkit.etl.stages.masks import rectified_prompts

        if not isinstance(pipeline_config, Pipeline):
            raise ConfigError(f"OnlinePerception: pipeline_config must be a flowkit.etl.pipeline.Pipeline (from "
                              f"load_pipeline), got {type(pipeline_config).__name__}; or use "
                              "OnlinePerception.from_recording_meta(calibration_path, prompts_path, pipeline)")
        # As the episode runner: pixel lengths scaled to the rig's image width.
        self.pipeline = _with_counts(pipeline_config.at_image_width(int(calibration.image_size[0])), num_queries,
                                     num_points)
        self.calibration = calibration
        alpha = 0.0
        if "rectify" in self.pipeline.stage_names:
            alpha = float(self.pipeline.stages[self.pipeline.index("rectify")].config.alpha)
        self.rect = compute_rectification(calibration, alpha=alpha)  # as the runner: same maps, same frames
        w, h = calibration.image_size
        # num_frames is unknown while streaming (0); no causal stage reads it, nor fps.
        self.ctx = EpisodeContext(episode=episode, num_frames=0, fps=0.0, image_size=(int(w), int(h)),
                                  calibration=calibration, rect=self.rect, prompts=prompts, meta={})
        self.online_stages, self.offline_stages = self._plan()
        if any("prompts" in o.spec.cls.inputs for o in self.online_stages):
            rectified_prompts(self.ctx, "online")  # a prompt outside the image fails here, not at frame 0
        self.num_tools = len(getattr(prompts, "tools", ()) or ())
        q = self.pipeline.stages[self.pipeline.index("queries")].config if "queries" in self.pipeline.stage_names else None
        self.num_queries: int | None = int(q.num_queries) if q is not None and hasattr(q, "num_queries") else None
        # The jaw carry of the splines stage (carry_radius_mm > 0), run frame by frame on lift3d and tools.
        sp = self.pipeline.stages[self.pipeline.index("splines")].config if "splines" in self.pipeline.stage_names else None
        self.carry_radius_m = float(getattr(sp, "carry_radius_mm", 0.0) or 0.0) * 1e-3
        if self.carry_radius_m > 0 and "tools" not in [o.spec.name for o in self.online_stages]:
            raise ConfigError(f"{self.pipeline.source}: splines.carry_radius_mm > 0 needs the tools stage online "
                              "(a causal tools stage before splines), or set splines.carry_radius_mm=0")
        self.reset()

    @classmethod
    def from_recording_meta(cls, calibration_path: str | Path, prompts_path: str | Path, pipeline: str | Path = "default",
                            overrides: tuple[str, ...] | list[str] = (), *, num_queries: int | None = None,
                            num_points: int | None = None) -> OnlinePerception:
        """Build from a recording's ``calibration.json`` and ``prompts.json`` and a pipeline name or YAML path
        with ``stage.field=value`` overrides, loaded exactly as ``flowkit extract`` loads them."""
        from flowkit.calib.loaders import load_calibration
        from flowkit.etl.prompts import load_prompts

        prompts_path = Path(prompts_path)
        calib = load_calibration(Path(calibration_path))
        prompts = load_prompts(prompts_path, episode=prompts_path.parent.name or "online")
        return cls(calib, prompts, load_pipeline(pipeline, tuple(overrides)), num_queries=num_queries,
                   num_points=num_points, episode=prompts_path.parent.name or "online")

    # ------------------------------------------------------------------ plan

    def _plan(self) -> tuple[list[_Online], list[str]]:
        """Which stages run online (in pipeline order) and which are offline only (:func:`online_plan`)."""
        return online_plan(self.pipeline)

    # ------------------------------------------------------------------ driving

    def reset(self) -> None:
        """Forget every stage's state; the next :meth:`step` is frame 0 again (masks from the prompts,
        queries sampled, object origin fixed)."""
        for o in getattr(self, "online_stages", []):
            if o.gen is not None and hasattr(o.gen, "close"):
                o.gen.close()
            o.stage = o.spec.build()
            o.feed = o.gen = o.core = None
        self._t = 0
        self._episode: dict[str, Arrays] = {}
        self._per_frame_names: dict[str, list[str]] = {}
        self._prev_cloud: np.ndarray | None = None
        self._q_last: np.ndarray | None = None
        self._carry = None  # flowkit.geometry.carry.JawCarry, made at frame 0 (carry_radius_m > 0)
        self._proprio: tuple[np.ndarray, np.ndarray] | None = None
        self._failed: str | None = None
        self.frame_outputs: dict[str, np.ndarray] = {}
        """The last step's per-frame stage outputs, ``"<slot>.<array>"`` -> array, exactly as the offline
        cache holds frame t of ``<slot>/<array>.npy`` (for inspection and tests)."""

    def _check_image(self, name: str, img: Any) -> np.ndarray:
        w, h = self.ctx.image_size
        arr = np.asarray(img)
        if arr.shape != (h, w, 3) or arr.dtype != np.uint8:
            raise InputError(
                f"OnlinePerception.step: {name} is {arr.shape} {arr.dtype} but the calibration says {w}x{h} "
                f"({self.calibration.source}: image_size); pass the raw {name.split('_')[0]} frame as an "
                f"(H, W, 3) = ({h}, {w}, 3) uint8 RGB array, or load the calibration of this camera")
        return arr

    def step(self, left_rgb: np.ndarray, right_rgb: np.ndarray, *, jaw_midpoint_world_m: np.ndarray | None = None,
             jaw_closed: np.ndarray | None = None) -> OnlineObservation:
        """Process one raw stereo frame: ``left_rgb``, ``right_rgb`` (H, W, 3) uint8 RGB at the calibration's
        size. Frame 0 (after construction or :meth:`reset`) initialises masks, queries and the object frame.

        ``jaw_midpoint_world_m`` (n_tools, 3) and ``jaw_closed`` (n_tools,), in the prompts' tool order and the
        calibration's world frame: the robot's own jaw state at this frame (kinematics and the jaw command), when
        the caller has it. Given, the jaw carry (``splines.carry_radius_mm``) uses them instead of the ``tools``
        stage's image estimates (a robot knows whether its jaw is closed, and how far it moved); the observation's
        jaw fields stay the tools stage's.

        Raises :class:`InputError` for images of the wrong shape or dtype; a stage failure is raised as
        :class:`StageError` and the session must be :meth:`reset` before the next step.
        """
        from flowkit.etl.runner import _FrameItem, _RightEye  # the runner's lazily-rectified frame item

        left_raw = self._check_image("left_rgb", left_rgb)
        right_raw = self._check_image("right_rgb", right_rgb)
        self._proprio = None  # checked before any stage runs: a bad call leaves the session as it was
        if jaw_midpoint_world_m is not None and jaw_closed is not None:
            mid = np.asarray(jaw_midpoint_world_m, dtype=np.float64).reshape(-1, 3)
            cl = np.asarray(jaw_closed, dtype=bool).reshape(-1)
            if mid.shape[0] != self.num_tools or cl.shape[0] != self.num_tools:
                raise InputError(f"OnlinePerception.step: jaw_midpoint_world_m {mid.shape} and jaw_closed {cl.shape} "
                                 f"must hold one row per prompted tool ({self.num_tools})")
            self._proprio = (mid, cl)
        if self._failed is not None:
            raise StageError(f"OnlinePerception: {self._failed} failed at an earlier frame; call reset() to start over")
        t, timings, cpu = self._t, {}, {}
        t_start, c_start = time.perf_counter(), time.process_time()
        left = cv2.remap(left_raw, *self.rect.map_left, interpolation=cv2.INTER_LINEAR)
        right_eye = _RightEye(np.ascontiguousarray(right_raw), self.rect.map_right)
        remap_ms, remap_cpu = (time.perf_counter() - t_start) * 1e3, (time.process_time() - c_start) * 1e3
        frame: dict[str, np.ndarray] = {}  # "<slot>.<array>" -> this frame's per-frame output
        for o in self.online_stages:
            slot = o.spec.name
            ts, cs = time.perf_counter(), time.process_time()
            try:
                out = self._run_stage(o, t, left, right_eye, frame, _FrameItem)
            except BaseException:
                self._failed = f"stage {slot}"
                raise
            if t == 0:
                self._per_frame_names[slot] = list(out)
            for k, v in out.items():
                frame[f"{slot}.{k}"] = v
            timings[slot] = (time.perf_counter() - ts) * 1e3
            cpu[slot] = (time.process_time() - cs) * 1e3
        timings["rectify"] = timings.get("rectify", 0.0) + remap_ms
        cpu["rectify"] = cpu.get("rectify", 0.0) + remap_cpu
        self.frame_outputs = frame
        to, co = time.perf_counter(), time.process_time()
        obs = self._observation(t, frame)
        timings["observation"] = (time.perf_counter() - to) * 1e3
        cpu["observation"] = (time.process_time() - co) * 1e3
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        cpu["total"] = (time.process_time() - c_start) * 1e3
        obs.timings_ms, obs.cpu_ms = timings, cpu
        self._t += 1
        return obs

    def _inputs(self, reads: list[str]) -> dict[str, Arrays]:
        """Upstream whole-episode arrays (fixed at frame 0), as the runner's ``inputs`` minus per-frame ones."""
        return {n: self._episode.get(n, {}) for n in reads if n not in SPECIAL_INPUTS}

    def _run_stage(self, o: _Online, t: int, left: np.ndarray, right_eye: Any, frame: dict[str, np.ndarray],
                   item_cls: Any) -> Arrays:
        reads_frames = o.stage.reads_frames() if isinstance(o.stage, FrameStage) else False
        item = item_cls(right_eye if reads_frames else None)
        if reads_frames:
            item["left"] = left
        for n in o.reads:
            for a in self._per_frame_names.get(n, ()):
                item[f"{n}.{a}"] = frame[f"{n}.{a}"]
        if isinstance(o.stage, FrameStage):
            if o.gen is None:
                o.feed = _PushFeed(o.spec.name, o.spec.impl)
                o.gen = iter(o.stage.process_frames(self.ctx, self._inputs(o.reads), o.feed))
            o.feed.push(item, t)
            try:
                out = next(o.gen)
            except StopIteration:
                raise StageError(f"stage {o.spec.name} ({o.spec.impl}) stopped yielding at frame {t}",
                                 episode=self.ctx.episode, stage=o.spec.name) from None
            if o.feed.pending:
                raise StageError(f"stage {o.spec.name} ({o.spec.impl}) yielded frame {t} without reading it; "
                                 "a FrameStage must read one frame per output", episode=self.ctx.episode,
                                 stage=o.spec.name)
            self._episode.setdefault(o.spec.name, {})
            return dict(out)
        if o.core is None:
            o.core = o.stage.frame_core(self.ctx, self._inputs(o.reads), dict(item))
            self._episode[o.spec.name] = dict(o.core.arrays)
        return dict(o.core.step(dict(item)))

    # ------------------------------------------------------------------ observation

    def _observation(self, t: int, frame: Mapping[str, np.ndarray]) -> OnlineObservation:
        # P_t as the dataset writer stores it: non-finite rows (count 0) become 0.
        pts = np.asarray(frame["pointclouds.points_obj_m"], dtype=np.float32)
        cloud = np.where(np.isfinite(pts), pts, 0.0).astype(np.float32)
        prev = cloud if self._prev_cloud is None else self._prev_cloud
        self._prev_cloud = cloud.copy()
        q = np.asarray(frame["lift3d.queries_obj_m"], dtype=np.float32)
        vis = np.asarray(frame["lift3d.visibility"], dtype=bool)
        k_real = q.shape[0]
        K = max(self.num_queries or k_real, k_real)
        if self._q_last is None:
            self._q_last = np.zeros((K, 3), dtype=np.float32)
        seen = vis & np.isfinite(q).all(axis=-1)
        self._q_last[:k_real][seen] = q[seen]
        visible = np.zeros(K, dtype=bool)
        visible[:k_real] = seen
        valid = np.zeros(K, dtype=bool)
        valid[:k_real] = True
        A = self.num_tools
        if "tools.jaw_midpoint_obj_m" in frame:
            jaw = np.asarray(frame["tools.jaw_midpoint_obj_m"], dtype=np.float32).reshape(-1, 3)
            closed = np.asarray(frame["tools.jaw_closed"], dtype=bool).reshape(-1)
        else:
            jaw, closed = np.full((A, 3), np.nan, np.float32), np.zeros(A, dtype=bool)
        if self.carry_radius_m > 0:  # the splines stage's jaw carry, causal: a lost query held by a closed jaw
            from flowkit.geometry.carry import JawCarry

            c_jaw, c_closed = jaw, closed
            if self._proprio is not None:  # the robot's own jaw state (step's jaw_midpoint_world_m / jaw_closed)
                # the object frame has the world's orientation: p_obj = p_world - origin_world_m
                origin = np.asarray(self._episode["lift3d"]["origin_world_m"], dtype=np.float64)
                c_jaw, c_closed = self._proprio[0] - origin, self._proprio[1]
            if self._carry is None:  # the robot's own jaw state is trusted (no closure misread: trust_jaw)
                self._carry = JawCarry(k_real, c_jaw.shape[0], radius_m=self.carry_radius_m,
                                       trust_jaw=self._proprio is not None)
            pos, carried = self._carry.step(q, seen, c_jaw, c_closed)
            self._q_last[:k_real][carried] = pos[carried]
            visible[:k_real] &= ~carried  # a track left behind by the jaw is not the object's
        return OnlineObservation(
            frame_index=t,
            cloud_obj_m=cloud,
            cloud_prev_obj_m=prev,
            queries_obj_m=self._q_last.copy(),
            query_visible=visible,
            query_valid=valid,
            jaw_midpoint_obj_m=jaw,
            jaw_closed=closed,
            origin_world_m=np.asarray(self._episode["lift3d"]["origin_world_m"], dtype=np.float64).copy(),
            T_world_cam=np.asarray(self.calibration.T_world_cam, dtype=np.float64).copy(),
            cloud_count=int(np.asarray(frame["pointclouds.count"])),
            jaw_valid=np.isfinite(jaw).all(axis=-1),
            T_world_rect=np.asarray(self.rect.T_world_rect, dtype=np.float64).copy(),
        )

    @property
    def frame_index(self) -> int:
        """The index the next :meth:`step` will have."""
        return self._t

    def warnings(self) -> list[str]:
        """The online stages' warnings so far (object mask lost, every query lost, fewer queries than K, ...),
        gathered as the offline runner does at the end of an episode (``finalize`` / the core's output)."""
        out: list[str] = []
        for o in self.online_stages:
            if o.gen is not None:
                out += [f"{o.spec.name}: {w}" for w in o.stage.finalize(self.ctx)[1].warnings]
            elif o.core is not None and getattr(o.core, "output", None) is not None:
                out += [f"{o.spec.name}: {w}" for w in o.core.output.warnings]
        return out

    def stage_outputs(self) -> dict[str, Arrays]:
        """Whole-episode arrays fixed at frame 0 per online stage (``queries.queries_uv``,
        ``lift3d.origin_world_m``, ...): for inspection and tests."""
        return {k: dict(v) for k, v in self._episode.items()}
