"""The Tool Flow baseline (ToolFlowNet-style, paper Table I) as a closed-loop *action policy*
(``flowkit deploy --policy tool_flow --checkpoint runs/tool_flow``).

The checkpoint is the SurgFlow generator trained on the tools' motion (``data.targets: tool``,
:mod:`flowkit.train.tool_flow`): its K queries are the tools' jaw midpoints, its output each midpoint's
displacement over H steps and the tool's closure. At each replanning

1. the queries are the arms' current jaw midpoints in the object frame, by the dataset's definition of
   ``observation.tool{i}.jaw_midpoint`` (:func:`jaw_midpoint_obj_m`: halfway between the jaw pivot, the tip, and
   the branch tips' midpoint), tool i being the arm the checkpoint's ``data.tools`` names (by name when they are
   the robot's arm names, else the i-th arm);
2. the generator predicts (P_{t-1}, P_t, Q_t) -> flow (K, H, 3), closure (K, H), one seeded sample;
3. each commanded arm's motion is decoded as a rigid motion: its translation is the predicted displacement of its
   jaw midpoint (the one point tracked per tool, so ToolFlowNet's fit over many tool points reduces to it); its
   rotation stays the current one, except while the arm is free and a grasp is predicted within the horizon: then
   it turns (slerp) toward the grasp orientation read from the object's geometry at the predicted grasp point
   (tissue: opposite the surface normal; needle: hinge along the tangent; both tilted toward the shaft), exactly as
   the SurgFlow controller's approach (:meth:`ContactFlowController._approach`), reached at the predicted closing
   step;
4. jaws (:func:`jaw_command`): the predicted grasp point is the real cloud point of P_t nearest the arm's
   predicted midpoint at the first step whose predicted closure exceeds 0.5
   (:func:`flowkit.train.metrics.tool_flow_grasp_point`); a free arm closes on arriving at the first waypoint
   whose commanded midpoint (or where it stands, if its midpoint already is) lies within ``close_distance_m`` of
   it: the chunk ends there with a dwell of ``controller.close_duration_s`` that closes the jaw, as the SurgFlow
   controller's approach ends; a closed arm opens at the first waypoint whose predicted closure falls below 0.5 (rigid motion decoding gives no release criterion of its own, the
   paper's point about handover);
5. the first ``controller.replan_steps`` steps are executed as waypoints one recorded frame
   (``controller.step_duration_s``) apart, as DP3's chunks are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowkit.control.config import ControllerConfig
from flowkit.control.controller import ArmDecision, ArmObservation, ControlChunk, Waypoint
from flowkit.errors import ConfigError, InputError
from flowkit.train.metrics import TOOL_CLOSURE_THRESHOLD, tool_flow_grasp_point


@dataclass(frozen=True, kw_only=True)
class ToolFlowPolicyConfig:
    """The jaw rule of the Tool Flow policy."""

    close_distance_m: float = 0.003
    """A free arm closes when its jaw midpoint is within this of its predicted grasp point, metres. 3 mm is the
    simulator's rigid-grasp tolerance (``flowkit.sim.grasp.GraspConfig.rigid_tolerance_m``: a needle is held when
    its centreline passes within 3 mm of the jaw midpoint), so closing farther away would miss."""
    closure_threshold: float = TOOL_CLOSURE_THRESHOLD
    """Predicted closure above this is a closing jaw (the grasp onset); below it a closed jaw opens."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.close_distance_m) and self.close_distance_m > 0):
            raise ConfigError(f"ToolFlowPolicyConfig.close_distance_m = {self.close_distance_m!r}; give metres > 0")
        if not 0.0 < self.closure_threshold < 1.0:
            raise ConfigError(f"ToolFlowPolicyConfig.closure_threshold = {self.closure_threshold!r}; give (0, 1)")


def jaw_midpoint_obj_m(T_obj_tip: np.ndarray, jaw_length_m: float, jaw_angle_rad: float) -> np.ndarray:
    """(3,) the jaw midpoint of a tip pose, object frame: halfway between the pivot (the tip) and the midpoint of the
    branch tips, ``tip + L/2 cos(max(jaw, 0)/2) z`` (``Arm.jaw_midpoint_world``, the dataset's ``jaw_midpoint``)."""
    T = np.asarray(T_obj_tip, np.float64)
    return T[:3, 3] + 0.5 * float(jaw_length_m) * math.cos(0.5 * max(float(jaw_angle_rad), 0.0)) * T[:3, 2]


def jaw_command(closed: bool, midpoints_m: np.ndarray, closure: np.ndarray, grasp_point_m: np.ndarray | None, *,
                current_m: np.ndarray | None = None, close_distance_m: float = 0.003,
                threshold: float = TOOL_CLOSURE_THRESHOLD) -> tuple[str | None, int]:
    """The jaw change of one arm over a chunk of n waypoints: (``close``/``open``/None, waypoint index).

    Args:
        closed: whether the jaw is (commanded) closed at the chunk's start.
        midpoints_m: (n, 3) the commanded jaw midpoints, metres, object frame.
        closure: (n,) the predicted closure at the waypoints' steps.
        grasp_point_m: (3,) the predicted grasp point, or None (no closing predicted within the horizon).
        current_m: (3,) the jaw midpoint now.

    Returns:
        A free jaw: (``close``, s) for the first waypoint s whose midpoint is within ``close_distance_m`` of
        ``grasp_point_m`` (the jaw closes on arriving there; s = -1: ``current_m`` already is, close where it
        stands); a closed jaw: (``open``, s) for the first waypoint s whose closure is below ``threshold`` (it opens
        as that waypoint starts); (None, -1) otherwise.
    """
    if closed:
        low = np.flatnonzero(np.asarray(closure, np.float64).reshape(-1) < threshold)
        return ("open", int(low[0])) if low.size else (None, -1)
    if grasp_point_m is None:
        return None, -1
    gp = np.asarray(grasp_point_m, np.float64).reshape(3)
    if current_m is not None and np.linalg.norm(np.asarray(current_m, np.float64) - gp) <= close_distance_m:
        return "close", -1
    mids = np.asarray(midpoints_m, np.float64).reshape(-1, 3)
    hit = np.flatnonzero(np.linalg.norm(mids - gp, axis=1) <= close_distance_m)
    return ("close", int(hit[0])) if hit.size else (None, -1)


def tool_arms(tools: Sequence[str], arm_names: Sequence[str], n_active: int, where: str) -> list[str]:
    """The arm of each tool (query i) of a checkpoint trained on ``tools``: by name when they are arm names of the
    robot, else tool i = arm i. Raises :class:`ConfigError` naming ``where`` when there are more tools than arms
    or a task's active arm (the first ``n_active``) is not among them."""
    tools, arms = list(tools), list(arm_names)
    if not tools:
        raise ConfigError(f"{where}: records no tools (config.yaml data.tools); retrain it with a Tool Flow preset")
    if len(tools) > len(arms):
        raise ConfigError(f"{where}: trained on K = {len(tools)} tools {tools} but the robot has {len(arms)} arms "
                          f"{arms}; train on a dataset of a robot with {len(tools)} arms")
    mapping = tools if set(tools) <= set(arms) else arms[: len(tools)]
    missing = [a for a in arms[:n_active] if a not in mapping]
    if missing:
        raise ConfigError(f"{where}: trained on K = {len(tools)} tools {tools}, which do not include the task's "
                          f"active arm(s) {missing} (arms {arms}); train on a dataset whose tools are those arms")
    return mapping


@dataclass
class _ArmJaw:
    closed: bool
    grasp_point_m: np.ndarray | None = None


def _slerp(R0: np.ndarray, R1: np.ndarray, frac: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation, Slerp

    if frac >= 1.0:
        return np.asarray(R1, np.float64)
    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))([frac]).as_matrix()[0]


@dataclass
class ToolFlowPolicy:
    """The tool-flow generator driving the arms (module docstring); deterministic given the seed."""

    predictor: object
    """A :class:`flowkit.model.Predictor` of a ``data.targets: tool`` checkpoint."""
    tools_to_arms: list[str]
    """Query i is the jaw midpoint of arm ``tools_to_arms[i]``."""
    object_kind: str
    """``tissue`` or ``needle``: the grasp-orientation rule."""
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    """Orientation parameters (``up_dir_obj``, ``approach_tilt``, ``normal_neighbors``, ``tangent_radius_m``), the
    executed steps per chunk (``replan_steps``) and their spacing (``step_duration_s``)."""
    cfg: ToolFlowPolicyConfig = field(default_factory=ToolFlowPolicyConfig)
    seed: int = 0
    n_active: int | None = None
    """Arms commanded: the first ``n_active`` of those given to :meth:`act` (None: all)."""
    name: str = "tool_flow"

    def __post_init__(self) -> None:
        self.reset()

    @property
    def horizon(self) -> int:
        """H of the checkpoint."""
        return int(self.predictor.horizon)

    def reset(self) -> None:
        """A new episode: restart the noise seeds and the jaw commands."""
        self._calls = 0
        self._jaw: dict[str, _ArmJaw] = {}

    def queries_of(self, arms: Sequence[ArmObservation], jaw_angle_rad: dict) -> np.ndarray:
        """(K, 3) Q_t: the jaw midpoints of the checkpoint's tools' arms now (object frame, metres)."""
        by = {a.name: a for a in arms}
        missing = [n for n in self.tools_to_arms if n not in by]
        if missing:
            raise InputError(f"tool_flow: the checkpoint's tools are arms {self.tools_to_arms}, but arms {missing} "
                             f"are not among the robot's {list(by)}")
        return np.stack([jaw_midpoint_obj_m(by[n].T_obj_tip, by[n].jaw_length_m, float(jaw_angle_rad.get(n, 0.0)))
                         for n in self.tools_to_arms])

    def act(self, obs, state, arms: Sequence[ArmObservation]) -> ControlChunk:
        """One replanning: the tool flow of the arms' jaw midpoints, decoded into waypoints and jaw commands.

        Args:
            obs: :class:`flowkit.deploy.policy.Observation` (clouds P_{t-1}, P_t and their counts).
            state: :class:`flowkit.deploy.policy.RolloutState`; ``jaw_angle_rad`` gives each arm's jaw angle.
            arms: every arm of the robot, in order (object frame).
        """
        jaws = dict(state.jaw_angle_rad)
        q = self.queries_of(arms, jaws)
        flow, closure = self.predict_tools(obs, q, seed=self.seed * 100_003 + self._calls)
        self._calls += 1
        n = int(obs.cloud_count) if obs.cloud_count is not None else len(obs.cloud_obj_m)
        return self.chunk_of(q, flow, closure, np.asarray(obs.cloud_obj_m, np.float64)[: max(1, n)], arms, jaws)

    def predict_tools(self, obs, queries_m: np.ndarray, *, seed: int, samples: int = 1,
                      noise_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The generator on the tools' jaw midpoints ``queries_m`` (K, 3) with the clouds of ``obs``, every query
        visible and known: flow (K, H, 3) metres and closure (K, H), float64, the mean of ``samples`` samples drawn
        from ``seed``. Raises :class:`InputError` for a non-finite prediction."""
        k, q = int(samples), np.asarray(queries_m, np.float32)
        rep = (lambda a: a if k == 1 else np.repeat(np.asarray(a)[None], k, axis=0))
        ones = np.ones(len(q), np.float32)
        flow, closure = self.predictor.predict(
            rep(np.asarray(obs.cloud_prev_obj_m, np.float32)), rep(np.asarray(obs.cloud_obj_m, np.float32)), q,
            seed=seed, noise_scale=noise_scale, count_prev=obs.cloud_prev_count, count_now=obs.cloud_count,
            query_visible=rep(ones), query_known=rep(ones))
        if k > 1:
            flow, closure = np.asarray(flow).mean(axis=0), np.asarray(closure).mean(axis=0)
        flow, closure = np.asarray(flow, np.float64), np.asarray(closure, np.float64)
        if not (np.isfinite(flow).all() and np.isfinite(closure).all()):
            raise InputError("Tool Flow prediction holds NaN or inf; the checkpoint is unusable here")
        return flow, closure

    def chunk_of(self, queries_m: np.ndarray, flow_m: np.ndarray, closure: np.ndarray, cloud_m: np.ndarray,
                 arms: Sequence[ArmObservation], jaw_angle_rad: dict) -> ControlChunk:
        """A tool-flow prediction -> the commanded arms' waypoints and jaw commands (module docstring, 3-5).

        Args:
            queries_m: (K, 3) the tools' jaw midpoints at t.  flow_m: (K, H, 3) their predicted displacements.
            closure: (K, H) predicted closure.  cloud_m: (N', 3) the real points of P_t (grasp points, geometry).
            arms: every arm of the robot.  jaw_angle_rad: arm name -> jaw angle now (rad).
        """
        c = self.controller
        n_steps = max(1, min(c.replan_steps, flow_m.shape[1]))
        by = {a.name: a for a in arms}
        commanded = [a.name for a in (arms[: self.n_active] if self.n_active else arms)]
        waypoints, decisions = {}, {}
        for name in commanded:
            if name not in self.tools_to_arms:
                continue
            i = self.tools_to_arms.index(name)
            a = by[name]
            st = self._jaw.setdefault(name, _ArmJaw(closed=bool(a.jaw_closed)))
            pos = queries_m[i] + flow_m[i]  # (H, 3) predicted jaw midpoints
            grasp = None if st.closed else tool_flow_grasp_point(pos, closure[i], cloud_m,
                                                                 threshold=self.cfg.closure_threshold)
            R_cur = a.T_obj_tip[:3, :3]
            R_grasp = None if grasp is None else self._grasp_rotation(a, cloud_m, grasp[1])
            mids = pos[:n_steps]
            change, at = jaw_command(st.closed, mids, closure[i, :n_steps], None if grasp is None else grasp[1],
                                     current_m=queries_m[i], close_distance_m=self.cfg.close_distance_m,
                                     threshold=self.cfg.closure_threshold)
            off = 0.5 * a.jaw_length_m * math.cos(0.5 * max(float(jaw_angle_rad.get(name, 0.0)), 0.0))
            last = at if change == "close" else n_steps - 1  # an approach ends where the jaw closes
            wps, T = [], a.T_obj_tip.copy()
            for s in range(last + 1):
                R = R_cur if R_grasp is None else _slerp(R_cur, R_grasp, (s + 1) / (grasp[0] + 1))
                T = np.eye(4)
                T[:3, :3] = R
                T[:3, 3] = mids[s] - off * R[:, 2]  # the jaw midpoint on its predicted position
                jaw = "open" if change == "open" and s == at else None
                wps.append(Waypoint(T_obj_tip=T, duration_s=c.step_duration_s, jaw=jaw, label=self.name))
            if change == "close":  # arrived: dwell and close, as the SurgFlow controller's approach ends
                wps.append(Waypoint(T_obj_tip=T.copy(), duration_s=c.close_duration_s, jaw="close", label=self.name))
            st.closed = {"close": True, "open": False}.get(change, st.closed)
            st.grasp_point_m = None if grasp is None else grasp[1]
            waypoints[name] = wps
            decisions[name] = ArmDecision(
                arm=name, action={"close": "approach", "open": "release"}.get(change, "track"),
                mode_after="holding" if st.closed else "free", jaw_closed_observed=bool(a.jaw_closed),
                grasp_point_m=None if grasp is None else np.asarray(grasp[1], np.float64),
                onset_step=None if grasp is None else int(grasp[0]))
        return ControlChunk(waypoints=waypoints, decisions=decisions)

    def _grasp_rotation(self, arm: ArmObservation, cloud_m: np.ndarray, point_m: np.ndarray) -> np.ndarray:
        """The SurgFlow controller's grasp orientation at ``point_m`` (its ``_approach``: geometry of P_t there,
        tilted toward the shaft through the grasp point when the arm's remote centre is known)."""
        from flowkit.control.orientation import needle_grasp_rotation, tissue_grasp_rotation

        c = self.controller
        shaft = arm.shaft_dir_obj
        if arm.remote_center_obj_m is not None:
            d = np.asarray(point_m, np.float64) - np.asarray(arm.remote_center_obj_m, np.float64)
            if np.linalg.norm(d) > 1e-9:
                shaft = d / np.linalg.norm(d)
        up = np.asarray(c.up_dir_obj, np.float64)
        if self.object_kind == "needle":
            return needle_grasp_rotation(cloud_m, point_m, up_dir=up, R_current=arm.T_obj_tip[:3, :3],
                                         shaft_dir=shaft, tilt=c.approach_tilt, radius_m=c.tangent_radius_m)
        return tissue_grasp_rotation(cloud_m, point_m, up_dir=up, R_current=arm.T_obj_tip[:3, :3], shaft_dir=shaft,
                                     tilt=c.approach_tilt, k=c.normal_neighbors)


def check_tool_flow_checkpoint(cfg) -> list[str]:
    """The arm of each tool of ``cfg.checkpoint`` (a :class:`DeployConfig`'s), refusing with :class:`ConfigError`
    (naming the checkpoint and the fix) a missing checkpoint, a dataset, a SurgFlow generator, a horizon shorter
    than ``controller.replan_steps``, or tools that disagree with the task's arms (:func:`tool_arms`)."""
    from flowkit.model.checkpoint import read_model_config
    from flowkit.robots.registry import get_robot
    from flowkit.sim.tasks.base import get_task
    from flowkit.train.tool_flow import TRAIN_COMMAND, require_generator_kind

    if cfg.checkpoint is None:
        raise ConfigError(f"--policy tool_flow needs --checkpoint runs/NAME (a run folder of `{TRAIN_COMMAND}`)")
    path = Path(cfg.checkpoint)
    if (path / "meta" / "info.json").is_file():
        raise ConfigError(f"{path}: this is a dataset, not a checkpoint; train Tool Flow on it with "
                          f"`flowkit train {path} --config tool_flow_cpu --out runs/tool_flow` and pass runs/tool_flow")
    try:
        kind = require_generator_kind(path, "tool", policy="tool_flow")
        h = read_model_config(kind.checkpoint).horizon
    except InputError as exc:  # not a checkpoint at all: refused before any rollout, like a bad option
        raise ConfigError(str(exc)) from None
    if h < cfg.controller.replan_steps:
        raise ConfigError(f"{kind.checkpoint}: horizon H = {h} is shorter than the controller's replan_steps = "
                          f"{cfg.controller.replan_steps}; lower --controller replan_steps or retrain with a longer H")
    arms = get_robot(cfg.robot, **dict(cfg.robot_options)).arm_names
    return tool_arms(kind.tools, arms, get_task(cfg.task).n_active_arms, str(kind.checkpoint))


_CACHE: dict[str, object] = {}


def build_tool_flow_policy(cfg, seed: int) -> ToolFlowPolicy:
    """The ``tool_flow`` policy of a :class:`DeployConfig` (its checkpoint checked, and loaded once per process)."""
    from flowkit.deploy.policy import object_kind
    from flowkit.model.predictor import Predictor
    from flowkit.sim.tasks.base import get_task

    mapping = check_tool_flow_checkpoint(cfg)
    key = str(Path(cfg.checkpoint).resolve())
    if key not in _CACHE:
        _CACHE[key] = Predictor.from_checkpoint(cfg.checkpoint)
    return ToolFlowPolicy(predictor=_CACHE[key], tools_to_arms=mapping, object_kind=object_kind(cfg.task),
                          controller=cfg.controller, seed=seed, n_active=get_task(cfg.task).n_active_arms)
