"""Run one simulated episode in memory: build the scene, load the robot, play the scripted expert, render
stereo frames and collect ground truth. No file I/O here (see :mod:`flowkit.sim.record`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pybullet as p

from flowkit.errors import ConfigError
from flowkit.sim.camera import (
    VIEWPOINTS,
    CameraMotion,
    Lighting,
    StereoCameraConfig,
    StereoRig,
    viewpoint_pose,
)
from flowkit.sim.grasp import GraspConfig, Grasper
from flowkit.sim.tasks.base import EXPERT_MODES, EpisodeContext, Outcome, get_task, interp_pose
from flowkit.sim.world import PhysicsConfig, SimulationUnstableError, SimWorld

#: Depth agreement (m) between a tracked point and the rendered surface for it to count as visible.
VISIBILITY_DEPTH_TOL_M = 0.003


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """Everything that defines one episode (together with the seed)."""

    task: str
    robot: str = "dvrk"
    robot_options: tuple[tuple[str, float], ...] = ()
    """Overrides of the robot's config fields, ``get_robot(robot, **dict(robot_options))``, e.g.
    ``(("noise_std_mm", 0.5), ("lag_time_constant_s", 0.05))`` for a less precise LapSurgie."""
    seed: int = 0
    camera: StereoCameraConfig = field(default_factory=StereoCameraConfig)
    viewpoint: str = "default"
    """Named viewpoint (``flowkit.sim.camera.VIEWPOINTS``)."""
    randomize_camera: bool = True
    """Jitter the viewpoint per seed."""
    camera_motion: CameraMotion | None = None
    """A smoothly moving endoscope (:class:`flowkit.sim.camera.CameraMotion`) about the viewpoint's pose, which
    stays frame 0's; None (default): a still endoscope. Images, depth, masks and visibility follow the moving
    camera; the expert's success check keeps rendering from the frame-0 pose."""
    fps: float = 15.0
    """Recorded frames per simulated second."""
    settle_s: float = 0.6
    """Simulated time before recording starts (soft bodies drape)."""
    expert_mode: str = "success"
    """'success', or a scripted failure: 'no_close' (never closes the jaw), 'wrong_region' (handover)."""
    final_rest_s: float = 0.0
    """Simulated seconds the scene rests (no motion, jaws as they are) after the expert's script, recorded as
    frames labelled ``rest``. A generator of horizon H learns the goal state, "nothing moves from here", only from
    frames whose whole horizon lies inside the recording: the tasks' own final holds (0.6-0.7 s) are shorter than
    H = 16 frames at 15 fps (1.07 s). Not applied to a ``driver`` (closed-loop rollouts)."""
    max_frames: int | None = None
    """Stop recording after this many frames (tests); None: the whole expert script."""
    center_world_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Scene centre on the tissue surface; robots' workspaces are built around the world origin."""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    record_depth: bool = True
    """Keep the left metric depth per frame (``gt/depth_left_m``)."""
    keep_right_depth: bool = False
    """Keep the right metric depth too (geometry tests)."""
    render_frames: bool = True
    """Render stereo images, depth and masks at every recorded frame. False runs the physics, the expert, the
    ground-truth tracks, contact and joints, and the success check (which renders the one segmentation it
    reads) only: success-rate and stability benchmarks. Such an episode has no images and cannot be written."""

    def __post_init__(self) -> None:
        if self.viewpoint not in VIEWPOINTS:
            raise ConfigError(f"EpisodeConfig.viewpoint = {self.viewpoint!r}; choose one of {sorted(VIEWPOINTS)}")
        if self.expert_mode not in EXPERT_MODES:
            raise ConfigError(f"EpisodeConfig.expert_mode = {self.expert_mode!r}; choose one of {EXPERT_MODES}")
        if not 1.0 <= self.fps <= 120.0:
            raise ConfigError(f"EpisodeConfig.fps = {self.fps!r}; give frames per second in [1, 120]")
        if self.seed < 0:
            raise ConfigError(f"EpisodeConfig.seed = {self.seed!r}; seeds are non-negative integers")
        if not all(isinstance(kv, tuple) and len(kv) == 2 and isinstance(kv[0], str) for kv in self.robot_options):
            raise ConfigError(f"EpisodeConfig.robot_options = {self.robot_options!r}; give (field name, value) pairs")
        if not 0.0 <= self.final_rest_s <= 30.0:
            raise ConfigError(f"EpisodeConfig.final_rest_s = {self.final_rest_s!r}; give simulated seconds in [0, 30]")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"EpisodeConfig.max_frames = {self.max_frames!r}; give >= 1 or None")


@dataclass
class EpisodeData:
    """One episode in memory. T frames, M tracked points, A arms (tools), H x W images."""

    config: EpisodeConfig
    task_description: str
    rig: StereoRig
    arm_names: tuple[str, ...]
    # Images, masks and visibility are None when ``config.render_frames`` is False.
    rgb_left: np.ndarray | None  # (T, H, W, 3) uint8
    rgb_right: np.ndarray | None  # (T, H, W, 3) uint8
    depth_left_m: np.ndarray | None  # (T, H, W) float32
    depth_right_m: np.ndarray | None  # (T, H, W) float32
    masks_object: np.ndarray | None  # (T, H, W) uint8 {0, 1}
    masks_tools: np.ndarray | None  # (T, H, W) uint8, 0 background, k + 1 for arm k
    tracks_world_m: np.ndarray  # (T, M, 3) float32
    track_visible: np.ndarray | None  # (T, M) bool
    contact: np.ndarray  # (T, M, A) bool
    jaw_closed: np.ndarray  # (T, A) bool
    jaw_points_world_m: np.ndarray  # (T, A, 3, 3) tip a, tip b, base
    robot_joints: np.ndarray  # (T, A, J) float32 (NaN-padded), jaw last
    joint_names: list[list[str]]
    ee_pose_world: np.ndarray  # (T, A, 4, 4) T_world_tip
    jaw_angle_rad: np.ndarray  # (T, A)
    phases: list[str]  # (T,) expert phase label per frame
    outcome: Outcome
    grasp_points_world_m: dict[str, list[float] | None]
    max_node_speed_m_s: float
    active_arms: tuple[str, ...]
    camera_pose_world: np.ndarray | None = None
    """(T, 4, 4) float64 ``T_world_cam`` of the left camera per frame when ``config.camera_motion`` is set
    (``rig.T_world_cam`` is frame 0's); None for a still endoscope."""

    @property
    def num_frames(self) -> int:
        """T."""
        return len(self.phases)


def _park_pose(arm) -> np.ndarray:
    """An idle arm's pose: its home tip pulled 3 cm back toward its remote centre and raised 1 cm."""
    T = np.array(arm.tip_pose())
    d = arm.remote_center_world() - T[:3, 3]
    T[:3, 3] += 0.03 * d / np.linalg.norm(d) + np.array([0.0, 0.0, 0.01])
    return T


def run_episode(cfg: EpisodeConfig, driver=None) -> EpisodeData:
    """Simulate one episode and return images and ground truth in memory.

    Failures of the expert (unreachable targets, an unstable soft body) end the episode early and are
    reported in ``outcome`` rather than raised, so failed demonstrations are kept.

    ``driver``: ``None`` plays the task's scripted expert. Otherwise a callable ``driver(ctx) -> Iterator[Segment]``
    that replaces it (a closed-loop policy, :mod:`flowkit.deploy.rollout`); it is lazy like the expert, reads
    the recorded frames and ground truth from ``ctx`` between segments, and is scored by the same success check.
    """
    from flowkit.robots import UnreachableTargetError, get_robot

    task = get_task(cfg.task)
    rng = np.random.default_rng(cfg.seed)
    center = np.asarray(cfg.center_world_m, float)
    T_world_cam = viewpoint_pose(cfg.viewpoint, center, rng if cfg.randomize_camera else None)
    rig = StereoRig(config=cfg.camera, T_world_cam=T_world_cam)
    lighting = Lighting.sample(rng)
    world = SimWorld(deformable=task.deformable, physics=cfg.physics)
    try:
        def render_seg_left() -> np.ndarray:
            return _render_left_seg(rig, lighting, world.client_id)

        scene = task.build(world, rng, center_world_m=center, render_seg_left=render_seg_left)
        robot = get_robot(cfg.robot, **dict(cfg.robot_options))
        robot.home()
        robot.connect(world.client_id)
        arm_names = tuple(robot.arm_names)
        arms = {n: robot.arm(n) for n in arm_names}
        if len(arm_names) < task.n_active_arms:
            raise ConfigError(f"task {cfg.task} needs {task.n_active_arms} arms but robot {cfg.robot} has {arm_names}")
        active = arm_names[: task.n_active_arms]
        tool_ids = {}
        for k, n in enumerate(arm_names):
            body = arms[n].body_id
            tool_ids[n] = body
            # Tools are kinematic: they act on objects only through grasp constraints, never by collision.
            for link in range(-1, p.getNumJoints(body, physicsClientId=world.client_id)):
                p.setCollisionFilterGroupMask(body, link, 0, 0, physicsClientId=world.client_id)
            if n not in active:
                arms[n].move_to(_park_pose(arms[n]))
        graspers = {n: Grasper(world, arms[n], cfg.grasp) for n in arm_names}
        ctx = EpisodeContext(world=world, scene=scene, rig=rig, arms=arms, graspers=graspers, rng=rng,
                             mode=cfg.expert_mode, active_arms=active, render_seg_left=render_seg_left, fps=cfg.fps,
                             task=task)
        dt = cfg.physics.dt_s
        ctrl_every = max(round(robot.control_dt_s / dt), 1)
        frame_every = max(round(1.0 / (cfg.fps * dt)), 1)

        def physics_step() -> None:
            before = {n: g.grasp for n, g in graspers.items()}
            for g in graspers.values():
                g.sync()
            for n, g in graspers.items():  # who already held the object when a grasp began (a handover's giver)
                if g.grasp is not None and g.grasp is not before[n]:
                    g.grasp.co_holders = tuple(m for m, o in graspers.items()
                                               if m != n and o.holding == g.grasp.object_name)
            world.step()

        n_settle = round(cfg.settle_s / dt)
        for i in range(n_settle):
            physics_step()
            if (i + 1) % frame_every == 0:
                world.check_stability(frame_every * dt)

        rec = _Recorder(cfg, rig, lighting, world, scene, arms, graspers, tool_ids)
        ctx.rgb_left_frames, ctx.rgb_right_frames = rec.buf["rgb_left"], rec.buf["rgb_right"]
        ctx.object_visible_history = rec.buf["visible"]
        ctx.jaw_points_history, ctx.jaw_closed_history = rec.buf["jaw_points"], rec.buf["jaw_closed"]
        outcome: Outcome | None = None
        step = 0
        try:
            rec.frame("start")
            ctx.object_history_world_m.append(rec.last_points)
            if cfg.max_frames is not None and rec.count >= cfg.max_frames:
                raise _StopRecording
            for seg in (expert_segments(task, ctx, cfg.final_rest_s) if driver is None else driver(ctx)):
                for n, cmd in seg.jaw.items():
                    arms[n].open() if cmd == "open" else arms[n].close()
                starts = {n: np.array(arms[n].tip_pose()) for n in seg.targets}
                n_steps = max(round(seg.duration_s / dt), 1)
                for i in range(n_steps):
                    if step % ctrl_every == 0 and seg.targets:
                        a = min(1.0, (i + ctrl_every) / n_steps)
                        for n, T1 in seg.targets.items():
                            arms[n].servo(interp_pose(starts[n], T1, a))
                    physics_step()
                    step += 1
                    if step % frame_every == 0:
                        world.check_stability(frame_every * dt)
                        rec.frame(seg.label)
                        ctx.object_history_world_m.append(rec.last_points)
                        if cfg.max_frames is not None and rec.count >= cfg.max_frames:
                            raise _StopRecording
        except _StopRecording:
            pass
        except UnreachableTargetError as e:
            outcome = Outcome(success=False, reason=f"unreachable: {e}")
        except SimulationUnstableError as e:
            outcome = Outcome(success=False, reason=f"unstable: {e}")
        if outcome is None:
            outcome = task.check_success(ctx)
        return rec.finish(task, outcome, arm_names, active, world.max_node_speed_seen_m_s)
    finally:
        world.close()


class _StopRecording(Exception):
    pass


def expert_segments(task, ctx, rest_s: float = 0.0):
    """The scripted expert's segments of ``task`` in episode ``ctx``, then a motionless ``rest`` segment of ``rest_s``
    seconds (none when 0; ``EpisodeConfig.final_rest_s``). Every driver that plays the expert goes through this."""
    from flowkit.sim.tasks.base import Segment

    yield from task.expert(ctx)
    if rest_s > 0:
        yield Segment(duration_s=rest_s, label="rest")


def _render_left_seg(rig: StereoRig, lighting: Lighting, client_id: int) -> np.ndarray:
    from flowkit.sim.camera import projection_matrix_gl, view_matrix_gl

    c = rig.config
    _, _, _, _, seg = p.getCameraImage(
        c.width, c.height, viewMatrix=view_matrix_gl(rig.T_world_cam),
        projectionMatrix=projection_matrix_gl(rig.K, c.width, c.height, c.near_m, c.far_m),
        renderer=p.ER_TINY_RENDERER, physicsClientId=client_id,
    )
    return np.asarray(seg, dtype=np.int32).reshape(c.height, c.width)


class _Recorder:
    """Collects per-frame images and ground truth."""

    def __init__(self, cfg, rig, lighting, world, scene, arms, graspers, tool_ids):
        self.cfg, self.rig, self.lighting, self.world, self.scene = cfg, rig, lighting, world, scene
        self.rig0 = rig  # the frame-0 rig; ``self.rig`` follows cfg.camera_motion frame by frame
        self.camera_poses: list[np.ndarray] = []
        self.arms, self.graspers, self.tool_ids = arms, graspers, tool_ids
        self.names = tuple(arms)
        self.buf: dict[str, list] = {k: [] for k in (
            "rgb_left", "rgb_right", "depth_left", "depth_right", "mask_obj", "mask_tools", "tracks", "visible",
            "contact", "jaw_closed", "jaw_points", "joints", "ee", "jaw_angle", "phase")}
        self.grasp_points: dict[str, list[float] | None] = {n: None for n in self.names}
        self.last_points = None
        self.count = 0

    def frame(self, phase: str) -> None:
        b = self.buf
        obj = self.scene.object
        pts = self.world.object_points_world(obj)
        self.last_points = pts
        b["tracks"].append(pts.astype(np.float32))
        if self.cfg.camera_motion is not None:
            T = self.cfg.camera_motion.T_world_cam(self.rig0.T_world_cam, self.count / self.cfg.fps)
            self.rig = replace(self.rig0, T_world_cam=T)
            self.camera_poses.append(T)
        if self.cfg.render_frames:
            self._images(pts)
        self._robot_state(pts, phase)
        self.count += 1

    def _images(self, pts: np.ndarray) -> None:
        """Stereo images, depth, masks and point visibility of the current state."""
        view = self.rig.render(p, self.lighting, client_id=self.world.client_id,
                               right_depth=self.cfg.keep_right_depth)
        b = self.buf
        b["rgb_left"].append(view.rgb_left)
        b["rgb_right"].append(view.rgb_right)
        if self.cfg.record_depth:
            b["depth_left"].append(view.depth_left_m)
        if self.cfg.keep_right_depth:
            b["depth_right"].append(view.depth_right_m)
        obj = self.scene.object
        obj_pixels = np.isin(view.seg_left, obj.body_ids)
        b["mask_obj"].append(obj_pixels.astype(np.uint8))
        tools = np.zeros(view.seg_left.shape, np.uint8)
        for k, n in enumerate(self.names):
            tools[view.seg_left == self.tool_ids[n]] = k + 1
        b["mask_tools"].append(tools)
        uv, z = self.rig.project(pts)
        H, W = view.seg_left.shape
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        vis = np.zeros(len(pts), bool)
        ii = np.nonzero(inside)[0]
        vis[ii] = obj_pixels[vi[ii], ui[ii]] & (
            np.abs(view.depth_left_m[vi[ii], ui[ii]] - z[ii]) < VISIBILITY_DEPTH_TOL_M
        )
        b["visible"].append(vis)

    def _robot_state(self, pts: np.ndarray, phase: str) -> None:
        """Contact, jaw and joint state of every arm (ground truth and action labels)."""
        b = self.buf
        obj = self.scene.object
        contact = np.zeros((len(pts), len(self.names)), bool)
        jc, jp, jq, ee, ja = [], [], [], [], []
        for k, n in enumerate(self.names):
            arm, g = self.arms[n], self.graspers[n]
            closed = bool(arm.jaw_closed)
            if closed and g.holding == obj.name:
                mid = arm.jaw_midpoint_world()
                contact[:, k] = np.linalg.norm(pts - mid, axis=1) <= self.cfg.grasp.contact_radius_m
                if g.grasp.anchored_nodes:
                    contact[g.grasp.anchored_nodes, k] = True
                if self.grasp_points[n] is None:
                    self.grasp_points[n] = [float(x) for x in g.grasp.grasp_point_world_m]
            jc.append(closed)
            jp.append(arm.jaw_tip_points_world())
            jq.append(arm.joint_positions)
            ee.append(arm.tip_pose())
            ja.append(arm.jaw_angle_rad)
        b["contact"].append(contact)
        b["jaw_closed"].append(jc)
        b["jaw_points"].append(np.stack(jp))
        J = max(len(q) for q in jq)
        b["joints"].append(np.stack([np.pad(np.asarray(q, float), (0, J - len(q)), constant_values=np.nan) for q in jq]))
        b["ee"].append(np.stack(ee))
        b["jaw_angle"].append(ja)
        b["phase"].append(phase)

    def finish(self, task, outcome, arm_names, active, max_speed) -> EpisodeData:
        b = self.buf

        def stacked(key: str) -> np.ndarray | None:
            return np.stack(b[key]) if b[key] else None

        return EpisodeData(
            config=self.cfg, task_description=task.description, rig=self.rig0, arm_names=arm_names,
            rgb_left=stacked("rgb_left"), rgb_right=stacked("rgb_right"),
            depth_left_m=stacked("depth_left"), depth_right_m=stacked("depth_right"),
            masks_object=stacked("mask_obj"), masks_tools=stacked("mask_tools"),
            tracks_world_m=np.stack(b["tracks"]), track_visible=stacked("visible"),
            contact=np.stack(b["contact"]), jaw_closed=np.array(b["jaw_closed"], bool),
            jaw_points_world_m=np.stack(b["jaw_points"]).astype(np.float32),
            robot_joints=np.stack(b["joints"]).astype(np.float32),
            joint_names=[list(self.arms[n].features.joint_names) for n in arm_names],
            ee_pose_world=np.stack(b["ee"]).astype(np.float32),
            jaw_angle_rad=np.array(b["jaw_angle"], np.float32), phases=list(b["phase"]), outcome=outcome,
            grasp_points_world_m=self.grasp_points, max_node_speed_m_s=float(max_speed), active_arms=active,
            camera_pose_world=np.stack(self.camera_poses) if self.camera_poses else None,
        )
