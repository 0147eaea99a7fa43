"""One closed-loop rollout: perceive -> predict contact flow -> controller -> robot, in the pybullet simulator.

:func:`run_rollout` is a plain function of (config, seed) returning a :class:`RolloutResult` (robomimic/LIBERO
style). The loop is a *driver* of :func:`flowkit.sim.episode.run_episode`: it replaces the scripted expert, so the
scene, the robot, the grasping, the recorded frames and the task's success rule are exactly those of
``flowkit sim record``. At each replanning it

1. perceives: ``online`` runs the extraction's own stages frame by frame on every rendered stereo frame since the
   last replanning (:class:`flowkit.etl.online.OnlinePerception`); ``true`` reads the simulator's points;
2. predicts Y_t with the policy (the generator, or the oracle's true future contact flow);
3. asks :class:`flowkit.control.ContactFlowController` for a chunk (gating, Eqs. 10-11); an *action policy*
   (``act`` instead of ``predict``: DP3, :mod:`flowkit.deploy.dp3_policy`) gives the chunk itself instead;
4. maps the chunk's object-frame tip poses to the world (``T_world_obj = (I, origin)``) and executes them through
   each arm's IK (dVRK remote-centre IK, LapSurgie's port-constrained IK and imprecise controller), one segment
   per waypoint, clamping at the joint limits like a joint-space controller (SATURATE_MAX_POSITION_M); then
   replans.

It stops on the task's success, at the time limit, or on a failure (an unreachable target, a prediction holding
NaN), which is recorded with its reason; nothing is raised for a failed rollout.
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from flowkit.control.controller import ArmObservation, ContactFlowController
from flowkit.deploy.config import DeployConfig
from flowkit.deploy.policy import Observation, RolloutState, build_policy
from flowkit.geometry.fps import farthest_point_sampling

#: Failure reasons of a rollout, in the order they are tested.
FAILURE_REASONS = ("unreachable", "prediction", "grasp missed", "slip", "object lost", "early release", "unstable",
                   "timeout", "error")


@dataclass
class RolloutEvent:
    """One thing that happened in a rollout, for the log and the recording."""

    t_s: float
    arm: str
    kind: str  # "close", "open", "grasped", "missed", "slipped", "released", "saturated", "object lost"
    detail: str = ""


@dataclass
class StepLog:
    """One replanning: what the policy predicted and what the controller commanded (object frame)."""

    frame: int
    origin_world_m: np.ndarray
    queries_obj_m: np.ndarray
    flow_obj_m: np.ndarray
    contact: np.ndarray
    decisions: dict
    commanded_world: dict  # arm -> (n, 4, 4) T_world_tip targets
    reached_world: dict = field(default_factory=dict)  # arm -> (4, 4) tip pose when the chunk ended
    query_valid: np.ndarray | None = None  # (K,) bool: the perception's valid queries (None: not recorded)


@dataclass
class RolloutResult:
    """One rollout's outcome (a JSON-lines record, less the logs)."""

    task: str
    robot: str
    policy: str
    seed: int
    viewpoint: str
    perception: str
    success: bool
    reason: str
    """'' on success, else one of FAILURE_REASONS."""
    detail: str
    num_frames: int
    sim_time_s: float
    wall_s: float
    replans: int
    events: list[RolloutEvent] = field(default_factory=list)
    latency_ms: dict = field(default_factory=dict)
    """Mean milliseconds per replanning of 'perception' (per frame), 'predict', 'control'."""
    steps: list[StepLog] = field(default_factory=list)

    def record(self) -> dict:
        """The JSON-lines record (without the per-step logs)."""
        d = asdict(self)
        d.pop("steps")
        return d


class _TruePerception:
    """The simulator's truth as perception (the ladder's top rung), built by the rules of ``flowkit sim dataset``
    (:mod:`flowkit.sim.truth_dataset`), so a model trained on true labels sees at deploy what it was trained on:
    the object frame's origin at the centroid of the visible frame-0 points, K queries by FPS over them, followed
    through the true tracks (always known), their true visibility, and P_t the visible points of frame t
    resampled like the ``pointclouds`` stage. When frames are not rendered (the oracle, whose contact flow does
    not depend on visibility) every simulator point is used (:meth:`_observe_unrendered`)."""

    def __init__(self, num_queries: int, num_points: int, seed: int):
        self.k, self.n, self.seed = num_queries, num_points, seed
        self.origin = None
        self.q_idx = self.p_idx = None

    @staticmethod
    def _visible(ctx, frame: int, m: int) -> np.ndarray:
        vis = ctx.object_visible_history
        return np.asarray(vis[frame], bool) if len(vis) > frame else np.ones(m, bool)

    def _cloud(self, ctx, frame: int) -> np.ndarray:
        from flowkit.etl.stages.pointclouds import resample_exact

        pts = np.asarray(ctx.object_history_world_m[frame], dtype=np.float64)
        vis = self._visible(ctx, frame, len(pts))
        if not vis.any():  # the whole object hidden at this frame: its true points rather than an empty cloud
            vis = np.ones(len(pts), bool)
        rows, count = resample_exact(pts[vis] - self.origin, self.n, fast=True)
        return rows.astype(np.float32), count

    def observe(self, ctx) -> Observation:
        t = len(ctx.object_history_world_m) - 1
        pts = np.asarray(ctx.object_history_world_m[t], dtype=np.float64)
        if not ctx.object_visible_history:
            return self._observe_unrendered(ctx, pts)
        if self.origin is None:
            vis0 = self._visible(ctx, t, len(pts))
            vis0 = vis0 if vis0.any() else np.ones(len(pts), bool)
            seen = np.flatnonzero(vis0)
            self.origin = pts[seen].mean(axis=0)
            self.q_idx = seen[farthest_point_sampling(pts[seen], min(self.k, len(seen)))]
        cloud, count = self._cloud(ctx, t)
        prev, count_prev = (cloud, count) if t < 1 else self._cloud(ctx, t - 1)
        q = (pts[self.q_idx] - self.origin).astype(np.float32)
        vis_q = self._visible(ctx, t, len(pts))[self.q_idx]
        return Observation(cloud_prev_obj_m=prev, cloud_obj_m=cloud, queries_obj_m=q,
                           query_valid=np.ones(len(q), bool), origin_world_m=self.origin,
                           query_visible=vis_q, cloud_count=count, cloud_prev_count=count_prev)

    def _observe_unrendered(self, ctx, pts: np.ndarray) -> Observation:
        """Without rendered frames (the oracle): every simulator point, queries by FPS from point 0, the cloud a
        fixed random draw of N points (the rung the oracle figures in docs/benchmarks.md were measured on)."""
        if self.origin is None:
            self.origin = pts.mean(axis=0)
            self.q_idx = farthest_point_sampling(pts, min(self.k, len(pts)), start_index=0)
            self.p_idx = np.random.default_rng(self.seed).choice(len(pts), self.n, replace=len(pts) < self.n)
        cloud = (pts[self.p_idx] - self.origin).astype(np.float32)
        hist = ctx.object_history_world_m
        prev = cloud if len(hist) < 2 else (np.asarray(hist[-2])[self.p_idx] - self.origin).astype(np.float32)
        q = (pts[self.q_idx] - self.origin).astype(np.float32)
        return Observation(cloud_prev_obj_m=prev, cloud_obj_m=cloud, queries_obj_m=q,
                           query_valid=np.ones(len(q), bool), origin_world_m=self.origin)


class _OnlinePerception:
    """The extraction's stages frame by frame on the rendered stereo frames (one pipeline, two drivers)."""

    def __init__(self, cfg: DeployConfig, ctx):
        import tempfile
        from pathlib import Path

        from flowkit.etl.online import OnlinePerception
        from flowkit.etl.pipeline import load_pipeline
        from flowkit.etl.prompts import load_prompts

        # The simulated annotator clicks on the first frame exactly as for a recording, and the prompts go through
        # the same file parser as a recording's prompts.json.
        with tempfile.TemporaryDirectory(prefix="flowkit-deploy-") as tmp:
            path = Path(tmp) / "prompts.json"
            path.write_text(json.dumps(_annotate_live(ctx, cfg)))
            prompts = load_prompts(path, episode=f"{cfg.task}_{cfg.robot}_live")
        self.driver = OnlinePerception(ctx.rig.calibration(), prompts, load_pipeline(cfg.pipeline, cfg.pipeline_overrides),
                                       episode=f"{cfg.task}_{cfg.robot}_live")
        self.fed = 0
        self.last = None
        self.known: np.ndarray | None = None
        self.counts: list[int] = []
        self.frame_ms: list[float] = []

    def observe(self, ctx) -> Observation:
        from flowkit.sim.truth_dataset import jaw_midpoint_world

        frames = len(ctx.rgb_left_frames)
        while self.fed < frames:
            t0 = time.perf_counter()
            # The robot's own jaw state at that frame (kinematics and jaw command, prompt order = robot order):
            # the jaw carry of a lifted object uses it (OnlinePerception.step).
            self.last = self.driver.step(ctx.rgb_left_frames[self.fed], ctx.rgb_right_frames[self.fed],
                                         jaw_midpoint_world_m=jaw_midpoint_world(ctx.jaw_points_history[self.fed]),
                                         jaw_closed=np.asarray(ctx.jaw_closed_history[self.fed], bool))
            self.frame_ms.append(1000 * (time.perf_counter() - t0))
            self.fed += 1
            vis = np.asarray(self.last.query_visible, bool)
            self.known = vis if self.known is None else (self.known | vis)
            self.counts.append(int(self.last.cloud_count))
        o = self.last
        valid = np.asarray(o.query_valid, bool) & np.all(np.isfinite(o.queries_obj_m), axis=1)
        return Observation(cloud_prev_obj_m=o.cloud_prev_obj_m, cloud_obj_m=o.cloud_obj_m,
                           queries_obj_m=np.nan_to_num(o.queries_obj_m), query_valid=valid,
                           origin_world_m=np.asarray(o.origin_world_m, float),
                           query_visible=np.asarray(o.query_visible, bool), query_known=self.known.copy(),
                           cloud_count=self.counts[-1], cloud_prev_count=self.counts[-2] if len(self.counts) > 1
                           else self.counts[-1])


def _annotate_live(ctx, cfg: DeployConfig) -> dict:
    """The simulated annotator's frame-0 prompts (:func:`flowkit.sim.record.annotate_prompts`) from live state."""
    from types import SimpleNamespace

    from flowkit.sim.record import annotate_prompts

    seg = ctx.render_seg_left()
    mask = np.isin(seg, ctx.scene.object.body_ids).astype(np.uint8)
    names = tuple(ctx.arms)
    jaw = np.stack([np.asarray(ctx.arms[n].jaw_tip_points_world(), float) for n in names])[None]
    data = SimpleNamespace(masks_object=mask[None], arm_names=names, rig=ctx.rig, jaw_points_world_m=jaw,
                           config=SimpleNamespace(task=cfg.task, seed=cfg.seed))
    return annotate_prompts(data)


def pipeline_sizes(pipeline: str, overrides: tuple[str, ...] = ()) -> tuple[int | None, int | None]:
    """(K, N): ``queries.num_queries`` and ``pointclouds.num_points`` of a pipeline with its overrides."""
    from flowkit.etl.pipeline import load_pipeline

    pl = load_pipeline(pipeline, tuple(overrides))

    def field(stage: str, name: str) -> int | None:
        if stage not in pl.stage_names:
            return None
        v = getattr(pl.stages[pl.index(stage)].config, name, None)
        return None if v is None else int(v)

    return field("queries", "num_queries"), field("pointclouds", "num_points")


def _arm_observation(arm, origin: np.ndarray) -> ArmObservation:
    T = np.array(arm.tip_pose(), dtype=np.float64)
    tip = T[:3, 3].copy()
    T[:3, 3] -= origin
    shaft = tip - np.asarray(arm.remote_center_world(), float)
    n = np.linalg.norm(shaft)
    return ArmObservation(name=arm.name, T_obj_tip=T, jaw_closed=bool(arm.jaw_closed),
                          jaw_length_m=float(arm.features.jaw_length_m), shaft_dir_obj=shaft / n if n > 0 else None,
                          remote_center_obj_m=np.asarray(arm.remote_center_world(), float) - origin)


#: Turns of an approach about its own axis tried, in order, when the arm cannot follow it (radians). The jaws are
#: symmetric (pi is the same grasp) and a wire or a fold between them is held over a range of hinge angles; the
#: turn keeps the jaw midpoint on the grasp point (it lies on the approach axis).
APPROACH_TURNS_RAD = tuple(np.deg2rad(a) for a in (0, 180, 15, -15, 195, 165, 30, -30, 210, 150, 45, -45, 225, 135))


#: IK solves per approach leg when checking reachability: as dense as the executed servo steps near a joint limit.
APPROACH_CHECK_SAMPLES = 24


def _turned(T: np.ndarray, angle_rad: float) -> np.ndarray:
    """Pose ``T`` turned by ``angle_rad`` about its own z (approach) axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = T[:3, :3] @ Rz
    return out


#: Extra tilts of an approach toward the arm's shaft (radians), tried with the first turns when no turn alone can be
#: followed: a wrist that cannot bend as far as the object's normal asks grasps the same point more along its shaft.
APPROACH_TILTS_RAD = tuple(np.deg2rad(a) for a in (10, 20, 30))
APPROACH_TILT_TURNS_RAD = APPROACH_TURNS_RAD[:2]


def _tilted(poses: list[np.ndarray], pivot: np.ndarray, toward: np.ndarray, angle_rad: float) -> list[np.ndarray]:
    """``poses`` turned rigidly about ``pivot`` so that their approach axis (z) tilts by ``angle_rad`` toward the
    unit direction ``toward`` (never past it)."""
    from scipy.spatial.transform import Rotation

    z = poses[-1][:3, 2]
    axis = np.cross(z, toward)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return poses
    angle = min(angle_rad, float(np.arctan2(s, z @ toward)))
    R = Rotation.from_rotvec(axis / s * angle).as_matrix()
    out = []
    for T in poses:
        T2 = np.array(T, dtype=np.float64)
        T2[:3, :3] = R @ T[:3, :3]
        T2[:3, 3] = R @ (T[:3, 3] - pivot) + pivot
        out.append(T2)
    return out


def reachable_approach(arm, poses_world: list[np.ndarray]) -> list[np.ndarray]:
    """The approach ``poses_world`` turned by the first of APPROACH_TURNS_RAD that the arm's IK can follow from its
    current pose; failing all, tilted toward the shaft by APPROACH_TILTS_RAD about the grasp point (the jaw
    midpoint of the last pose) with the first turns; unchanged when none can (executing it then reports the
    unreachable target)."""
    from flowkit.sim.tasks.base import path_reachable

    for a in APPROACH_TURNS_RAD:
        cand = [_turned(T, a) for T in poses_world]
        if path_reachable(arm, cand, samples=APPROACH_CHECK_SAMPLES):
            return cand
    last = poses_world[-1]
    pivot = last[:3, 3] + 0.5 * arm.features.jaw_length_m * last[:3, 2]
    shaft = pivot - np.asarray(arm.remote_center_world(), float)
    shaft /= max(np.linalg.norm(shaft), 1e-12)
    for tilt in APPROACH_TILTS_RAD:
        for a in APPROACH_TILT_TURNS_RAD:
            cand = _tilted([_turned(T, a) for T in poses_world], pivot, shaft, tilt)
            if path_reachable(arm, cand, samples=APPROACH_CHECK_SAMPLES):
                return cand
    return poses_world


#: How far a commanded tip pose may be moved to bring the arm back inside its joint limits (metres, radians): a
#: real arm's joint-space controller clamps at a limit, so a target a hair beyond one (Eq. 10's rotation asking
#: 0.1 deg more wrist yaw than the PSM has) is executed as the nearest pose within the limits
#: (``Arm.saturate_at_limits``) instead of ending the rollout. Beyond these the target stays unreachable and the
#: rollout fails with that reason. The scripted expert runs without it.
SATURATE_MAX_POSITION_M = 2e-3
SATURATE_MAX_ROTATION_RAD = float(np.deg2rad(6.0))


def _segments(chunk, arms: dict, origin: np.ndarray) -> list:
    """Merge each arm's waypoints into simulator Segments cut at the union of their time boundaries.

    An arm's target at a boundary is the pose along its own path there (from its pose at the chunk start,
    linear position, slerped rotation); an arm whose waypoints end early holds. A jaw command applies at the
    start of its waypoint.
    """
    from flowkit.sim.tasks.base import Segment, interp_pose

    plans = {}
    for name, wps in chunk.waypoints.items():
        if not wps:
            continue
        world = []
        for w in wps:
            T = np.array(w.T_obj_tip, dtype=np.float64)
            T[:3, 3] += origin
            world.append(T)
        if wps[-1].jaw == "close":  # an approach: turned about its axis until the arm can follow it
            world = reachable_approach(arms[name], world)
        starts = np.cumsum([0.0] + [w.duration_s for w in wps])
        plans[name] = (wps, [np.array(arms[name].tip_pose(), dtype=np.float64)] + world, starts)
    bounds = sorted({round(float(t), 9) for _, _, st in plans.values() for t in st})
    segs = []
    for a, b in itertools.pairwise(bounds):
        targets, jaw, label = {}, {}, ""
        for name, (wps, poses, starts) in plans.items():
            if a >= starts[-1] - 1e-9:
                continue
            i = int(np.searchsorted(starts, a + 1e-9, side="right")) - 1  # waypoint active on [a, b)
            w = wps[i]
            if abs(a - starts[i]) < 1e-9 and w.jaw is not None:
                jaw[name] = w.jaw
            frac = 1.0 if w.duration_s <= 0 else min(1.0, (b - starts[i]) / w.duration_s)
            targets[name] = interp_pose(poses[i], poses[i + 1], frac)
            label = label or w.label
        segs.append(Segment(duration_s=b - a, targets=targets, jaw=jaw, label=label or "hold"))
    return segs


def run_rollout(cfg: DeployConfig, seed: int, *, keep_steps: bool = False) -> RolloutResult:
    """One seeded closed-loop rollout of ``cfg.policy`` on ``cfg.task`` / ``cfg.robot`` (module docstring).

    Never raises for a rollout that goes wrong: anything but bad configuration (``FlowkitError`` raised before the
    rollout starts) is recorded as a failed rollout with reason ``error`` and the exception in ``detail``.
    """
    from flowkit.errors import ConfigError

    t_wall = time.perf_counter()
    try:
        return _run_rollout(cfg, seed, keep_steps=keep_steps)
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001  (one broken rollout must not stop the batch)
        return RolloutResult(task=cfg.task, robot=cfg.robot, policy=cfg.policy, seed=seed, viewpoint=cfg.viewpoint,
                             perception=cfg.perception, success=False, reason="error",
                             detail=f"{type(e).__name__}: {e}", num_frames=0, sim_time_s=0.0,
                             wall_s=time.perf_counter() - t_wall, replans=0)


def _run_rollout(cfg: DeployConfig, seed: int, *, keep_steps: bool) -> RolloutResult:
    from flowkit.sim.episode import run_episode
    from flowkit.sim.tasks.base import Segment

    t_wall = time.perf_counter()
    policy = build_policy(cfg.policy, cfg, seed)
    policy.reset()
    info: dict = {"events": [], "steps": [], "failure": None, "replans": 0, "lat": {"predict": [], "control": []},
                  "perception": None}

    def driver(ctx):
        arms = ctx.arms
        names = tuple(ctx.active_arms)
        for n in names:
            arms[n].saturate_at_limits(SATURATE_MAX_POSITION_M, SATURATE_MAX_ROTATION_RAD)
        controller = ContactFlowController(cfg.controller, names)
        controller.reset()
        perception = (_TruePerception(cfg.num_queries, cfg.num_points, seed) if cfg.perception == "true"
                      else _OnlinePerception(cfg, ctx))
        info["perception"] = perception
        obj_name = ctx.scene.object.name
        dt_frame = 1.0 / ctx.fps
        last_frames = len(ctx.object_history_world_m)
        t_sim = 0.0
        holding_prev = {n: False for n in names}
        jaw_cmd = {n: None for n in names}
        sat_prev = {n: 0 for n in names}
        lost_logged: dict[str, bool] = {}
        while t_sim < cfg.duration_s:
            if t_sim > 0 and ctx.task.check_success(ctx).success:
                return
            frames_now = len(ctx.object_history_world_m)
            obs = perception.observe(ctx)
            holding = sum(ctx.graspers[n].holding == obj_name for n in names)
            state = RolloutState(frames_elapsed=frames_now - last_frames, holding=holding,
                                 points_world_m=np.asarray(ctx.object_history_world_m[-1], float),
                                 jaw_angle_rad={n: float(arms[n].jaw_angle_rad) for n in arms})
            last_frames = frames_now
            t0 = time.perf_counter()
            try:
                if hasattr(policy, "act"):  # an action policy (DP3): its chunk is executed without the controller
                    pred = None
                    chunk = policy.act(obs, state, [_arm_observation(arms[n], obs.origin_world_m) for n in arms])
                    t1 = time.perf_counter()
                else:
                    pred = policy.predict(obs, state)
                    t1 = time.perf_counter()
                    chunk = controller.step(pred, [_arm_observation(arms[n], obs.origin_world_m) for n in names])
            except Exception as e:  # noqa: BLE001  (a failed prediction or decision ends this rollout only)
                info["failure"] = ("prediction", f"{type(e).__name__}: {e}")
                return
            t2 = time.perf_counter()
            info["lat"]["predict"].append(1000 * (t1 - t0))
            info["lat"]["control"].append(1000 * (t2 - t1))
            info["replans"] += 1
            for n, d in chunk.decisions.items():  # the follow check (ControllerConfig.follow_check_m), once a grasp
                if not getattr(d, "object_follows", True) and not lost_logged.get(n):
                    lost_logged[n] = True
                    info["events"].append(RolloutEvent(
                        t_sim, n, "object lost", f"the jaw moved {1000 * d.jaw_moved_m:.1f} mm since the grasp, the "
                        f"perceived grasped queries {1000 * d.object_moved_m:.1f} mm"))
                elif getattr(d, "action", "") == "approach":
                    lost_logged[n] = False
            segs = _segments(chunk, arms, obs.origin_world_m)
            if not segs or sum(s.duration_s for s in segs) <= 0:
                segs = [Segment(duration_s=cfg.controller.replan_steps * dt_frame, label="hold")]
            commanded = {}
            for s in segs:
                targets = dict(s.targets)
                for n, T in targets.items():
                    commanded.setdefault(n, []).append(T)
                for n, c in s.jaw.items():
                    jaw_cmd[n] = c
                    info["events"].append(RolloutEvent(t_sim, n, c))
                yield Segment(duration_s=s.duration_s, targets=targets, jaw=s.jaw, label=s.label)
                t_sim += s.duration_s
                for n in names:
                    h = ctx.graspers[n].holding == obj_name
                    if h and not holding_prev[n]:
                        info["events"].append(RolloutEvent(t_sim, n, "grasped"))
                    elif holding_prev[n] and not h:
                        kind = "released" if jaw_cmd[n] == "open" else "slipped"
                        info["events"].append(RolloutEvent(t_sim, n, kind))
                    holding_prev[n] = h
            for n in names:
                if arms[n].saturated_steps > sat_prev[n]:
                    info["events"].append(RolloutEvent(t_sim, n, "saturated",
                                                       f"{arms[n].saturated_steps - sat_prev[n]} servo steps at the joint limits"))
                    sat_prev[n] = arms[n].saturated_steps
                missed = jaw_cmd[n] == "close" and arms[n].jaw_closed and ctx.graspers[n].holding is None
                if missed and not any(e.arm == n and e.kind == "missed" for e in info["events"][-3:]):
                    info["events"].append(RolloutEvent(t_sim, n, "missed"))
            if keep_steps:
                if pred is None:  # an action policy predicts no contact flow: logged as zero flow and contact
                    k = len(obs.queries_obj_m)
                    flow_log, contact_log = np.zeros((k, 1, 3)), np.zeros((k, 1))
                else:
                    flow_log, contact_log = pred.flow_m, pred.contact
                info["steps"].append(StepLog(
                    frame=frames_now, origin_world_m=obs.origin_world_m, queries_obj_m=obs.queries_obj_m,
                    flow_obj_m=flow_log, contact=contact_log,
                    decisions={n: d for n, d in chunk.decisions.items()},
                    commanded_world={n: np.stack(v) for n, v in commanded.items()},
                    reached_world={n: np.array(arms[n].tip_pose()) for n in names},
                    query_valid=np.asarray(obs.query_valid, bool).copy()))

    # Frames are rendered for the online perception (its input) and for a model on true perception (the true
    # visibility the truth dataset holds); the oracle's true perception needs none.
    render = cfg.perception == "online" or cfg.policy != "oracle"
    data = run_episode(cfg.episode_config(seed, render=render), driver=driver)
    success = bool(data.outcome.success) and info["failure"] is None
    reason, detail = "", data.outcome.reason
    if not success:
        reason, detail = _classify(data.outcome.reason, info)
    perc = info["perception"]
    lat = {k: float(np.mean(v)) if v else float("nan") for k, v in info["lat"].items()}
    if perc is not None and getattr(perc, "frame_ms", None):
        lat["perception_per_frame"] = float(np.mean(perc.frame_ms))
    return RolloutResult(
        task=cfg.task, robot=cfg.robot, policy=cfg.policy, seed=seed, viewpoint=cfg.viewpoint,
        perception=cfg.perception, success=success, reason=reason, detail=detail, num_frames=data.num_frames,
        sim_time_s=data.num_frames / cfg.episode_config(seed, render=False).fps, wall_s=time.perf_counter() - t_wall,
        replans=info["replans"], events=info["events"], latency_ms=lat, steps=info["steps"])


def _classify(outcome_reason: str, info: dict) -> tuple[str, str]:
    """(reason, detail) of a failed rollout: the first of FAILURE_REASONS that its events show."""
    if outcome_reason.startswith("unreachable"):
        return "unreachable", outcome_reason
    if info["failure"] is not None:
        return info["failure"]
    kinds = [e.kind for e in info["events"]]
    if "slipped" in kinds:
        return "slip", outcome_reason
    if "object lost" in kinds:  # the perceived grasped object stayed behind its jaw (ControllerConfig.follow_check_m)
        lost = next(e for e in info["events"] if e.kind == "object lost")
        return "object lost", f"{outcome_reason}; {lost.arm} at {lost.t_s:.1f} s: {lost.detail}"
    if "released" in kinds:
        return "early release", outcome_reason
    if "missed" in kinds and "grasped" not in kinds:
        return "grasp missed", outcome_reason
    if outcome_reason.startswith("unstable"):
        return "unstable", outcome_reason
    return "timeout", outcome_reason
