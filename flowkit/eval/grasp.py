"""Grasp-point accuracy at decision states drawn in simulation from the evaluation seeds (Table II).

A decision state is ``lead_frames`` (``flowkit eval``: ``decision_lead_frames``, default 16 = H) before the onset of an
arm's first true grasp in the scripted demonstration of an evaluation seed
(:func:`flowkit.train.evaluation.grasp_onsets`: one per arm for bimanual_reveal, the receiver's for
needle_handover): the grasp is ahead within the horizon but has not begun, so no method is shown the jaw on it. Its observation P_{t-1}, P_t, Q_t is built by the deploy's true perception
(``flowkit.deploy.rollout._TruePerception``: object frame at the centroid of the points visible at frame 0, K
queries by FPS, their true tracks and visibility, N cloud points) from the rendered demonstration, so a model sees
what ``flowkit deploy --perception true`` gives it; the simulator's grasp point is the truth. Each method's grasp
point then comes from :func:`flowkit.train.evaluation.grasp_selections` (``select_grasp_points`` with the paper's
rules; Euclidean error for tissue, along the needle arc for needles), so this module adds only the sampling of
states and what the grasp log keeps of each (:func:`grasp_log_fields`: the points the strip figure draws); the
statistics are :func:`flowkit.train.metrics.grasp_point_summary`'s.

Tool Flow (:data:`TOOL_FLOW_RULE`) reads its own generator, whose queries are the tools' jaw midpoints: a decision
state also keeps each arm's jaw midpoint at the decision frame (``tool_midpoints_obj_m``, the dataset's
``observation.tool{i}.jaw_midpoint`` definition from the simulator's jaw keypoints, in the same object frame), and
:func:`predict_tool_flow` runs the checkpoint on them with the state's P_{t-1}, P_t (as SurgFlow's prediction:
the mean of ``grasp_samples`` samples, seeded per state). :func:`tool_flow_selection` then takes, for the grasping
arm (both arms for bimanual_reveal, as every rule proposes two points there), the valid object query nearest the
tool's predicted position at its first predicted closing step, or at its closest approach when no closing is
predicted within the horizon (:func:`flowkit.train.metrics.tool_flow_decision_grasp_point`), and scores it with
the other rules' error (:func:`flowkit.train.evaluation.grasp_point_error_mm`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from flowkit.errors import ConfigError, InputError
from flowkit.train.evaluation import (
    NEEDLE_TASKS,
    DecisionState,
    grasp_onsets,
    grasp_point_error_mm,
    grasp_proposals,
    grasp_selections,
)
from flowkit.train.metrics import (
    GRASP_METHODS,
    TOOL_CLOSURE_THRESHOLD,
    fit_circle,
    tool_flow_decision_grasp_point,
)

__all__ = ["GRASP_RULES", "TOOL_FLOW_RULE", "GraspSelection", "SimDecisionState", "ToolFlowPrediction",
           "grasp_log_fields", "method_grasp_error", "method_grasp_selection", "predict_tool_flow",
           "sim_decision_states", "state_points", "tool_flow_predictions", "tool_flow_selection"]

#: Tool Flow's grasp rule: reads a :class:`ToolFlowPrediction` (the tools' own predicted motion and closure), not
#: the object queries' contact flow that :func:`flowkit.train.metrics.select_grasp_points` ranks.
TOOL_FLOW_RULE = "tool_flow"
#: Every grasp rule a :class:`flowkit.eval.methods.Method` may name.
GRASP_RULES: tuple[str, ...] = (*GRASP_METHODS, TOOL_FLOW_RULE)

#: Rounding of the positions kept in the grasp log, mm (0.1 mm keeps a K x 3 query set small and is far below
#: the errors measured).
LOG_DECIMALS_MM = 1


@dataclass
class SimDecisionState:
    """A decision state with the observation the methods predict from."""

    state: DecisionState
    """``episode`` holds the evaluation seed; ``grasp_point_m`` is object frame, metres."""
    observation: object
    """:class:`flowkit.deploy.policy.Observation` at the decision frame."""
    points_world_m: np.ndarray
    """(M, 3) true simulator points at the decision frame (a policy's :class:`RolloutState`)."""
    tool_midpoints_obj_m: dict[str, np.ndarray] = field(default_factory=dict)
    """Arm name -> (3,) its jaw midpoint p^jaw at the decision frame, metres, object frame (the dataset's
    ``observation.tool{i}.jaw_midpoint``): Tool Flow's queries."""


def sim_decision_states(deploy_cfg, seed: int, *, lead_frames: int = 0) -> tuple[list[SimDecisionState], str]:
    """The decision states of one evaluation seed's scripted demonstration and a note ('' when there are some).

    Args:
        deploy_cfg: a :class:`flowkit.deploy.config.DeployConfig` of the task and robot (its ``num_queries``,
            ``num_points`` and ``resolution`` are used).
        lead_frames: the state is this many frames before each grasp onset (clamped to frame 1); its true grasp
            point is the grasped material point where it is at that frame (the true surface point nearest the
            simulator's grasp point at the onset, moved with its track: a needle the giver carries before the
            receiver's onset moves with it).
    """
    from flowkit.deploy.rollout import _TruePerception
    from flowkit.sim.episode import run_episode
    from flowkit.sim.truth_dataset import jaw_midpoint_world

    data = run_episode(deploy_cfg.episode_config(seed, render=True))
    task = deploy_cfg.task
    tracks = np.asarray(data.tracks_world_m, np.float64)
    vis = (np.asarray(data.track_visible, bool) if data.track_visible is not None
           else np.ones(tracks.shape[:2], bool))
    # (T, A, 3) p^jaw, world: the definition `flowkit sim dataset` writes as observation.tool{i}.jaw_midpoint
    mids_world = jaw_midpoint_world(np.asarray(data.jaw_points_world_m, np.float64))
    out: list[SimDecisionState] = []
    for arm, onset in grasp_onsets(data.contact, list(data.arm_names), task):
        gp = data.grasp_points_world_m.get(arm)
        if gp is None:
            continue
        t = max(int(onset) - int(lead_frames), 1) if lead_frames else int(onset)
        if t != onset:  # the grasped material point, where it is at the decision frame
            j = int(np.argmin(np.linalg.norm(tracks[onset] - np.asarray(gp, np.float64), axis=1)))
            gp = np.asarray(gp, np.float64) + (tracks[t, j] - tracks[onset, j])
        perc = _TruePerception(deploy_cfg.num_queries, deploy_cfg.num_points, seed)
        # The first call fixes the object frame and the queries at frame 0, as in a rollout.
        perc.observe(SimpleNamespace(object_history_world_m=[tracks[0]], object_visible_history=[vis[0]]))
        obs = perc.observe(SimpleNamespace(object_history_world_m=list(tracks[: t + 1]),
                                           object_visible_history=list(vis[: t + 1])))
        origin = np.asarray(obs.origin_world_m, np.float64)
        circle = fit_circle(tracks[t] - origin) if task in NEEDLE_TASKS else None
        state = DecisionState(episode=seed, row=-1, frame=t, arm=arm, task=task,
                              grasp_point_m=np.asarray(gp, np.float64) - origin, needle_circle=circle)
        tools = {a: mids_world[t, i] - origin for i, a in enumerate(data.arm_names)}
        out.append(SimDecisionState(state=state, observation=obs, points_world_m=tracks[t], tool_midpoints_obj_m=tools))
    note = "" if out else f"seed {seed}: the scripted demonstration has no grasp ({data.outcome.reason})"
    return out, note


@dataclass
class GraspSelection:
    """One grasp rule's choice at one decision state."""

    points_obj_m: np.ndarray
    """(n, 3) selected grasp points, metres, object frame (n = 2 for bimanual_reveal; 0 rows: no usable query)."""
    error_mm: float
    """Error of the nearest selected point (NaN without one)."""
    detail: dict = field(default_factory=dict)
    """What the grasp log keeps besides the points (Tool Flow: :func:`tool_flow_selection`'s ``tool_flow``)."""


def _valid_queries(ds: SimDecisionState) -> np.ndarray:
    """(K, 3) Q_t of the state, NaN where not valid (padding or unknown): the candidates of every rule."""
    q = np.asarray(ds.observation.queries_obj_m, np.float64)
    return np.where(np.asarray(ds.observation.query_valid, bool)[:, None], q, np.nan)


def _inputs(ds: SimDecisionState, prediction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = _valid_queries(ds)
    if prediction is None:
        flow, contact = np.zeros((len(q), 1, 3)), np.zeros((len(q), 1))
    else:
        flow, contact = np.asarray(prediction.flow_m, np.float64), np.asarray(prediction.contact, np.float64)
    return q, flow, contact


def method_grasp_selection(rule: str, ds: SimDecisionState, prediction, *, seed: int, top_k: int) -> GraspSelection:
    """The grasp point(s) one rule of :data:`GRASP_RULES` selects at one decision state and their error;
    ``prediction`` is a :class:`ContactFlowPrediction` (None for ``random``, which reads no prediction), for
    :data:`TOOL_FLOW_RULE` a :class:`ToolFlowPrediction` (:func:`tool_flow_selection`)."""
    if rule == TOOL_FLOW_RULE:
        if not isinstance(prediction, ToolFlowPrediction):
            raise ConfigError(f"grasp rule {TOOL_FLOW_RULE!r} reads a Tool Flow prediction (predict_tool_flow), got "
                              f"{type(prediction).__name__}")
        return tool_flow_selection(ds, prediction)
    if rule not in GRASP_METHODS:
        raise ConfigError(f"unknown grasp rule {rule!r}; use one of {list(GRASP_RULES)}")
    q, flow, contact = _inputs(ds, prediction)
    pts, err = grasp_selections(ds.state, q, flow, contact, seed=seed, top_k=top_k)[rule]
    return GraspSelection(points_obj_m=np.asarray(pts, np.float64).reshape(-1, 3), error_mm=float(err))


def method_grasp_error(rule: str, ds: SimDecisionState, prediction, *, seed: int, top_k: int) -> float:
    """Grasp-point error (mm) of one rule at one decision state (:func:`method_grasp_selection`'s error)."""
    return method_grasp_selection(rule, ds, prediction, seed=seed, top_k=top_k).error_mm


# --- Tool Flow (its own generator on the tools' jaw midpoints) ---------------------------------------------


@dataclass
class ToolFlowPrediction:
    """A Tool Flow generator's prediction at one decision state, object frame, metres."""

    tools_to_arms: list[str]
    """Query i is the jaw midpoint of arm ``tools_to_arms[i]`` (the checkpoint's ``data.tools``)."""
    queries_obj_m: np.ndarray
    """(K, 3) the tools' jaw midpoints at the decision frame (the queries the generator saw)."""
    flow_m: np.ndarray
    """(K, H, 3) their predicted displacements."""
    closure: np.ndarray
    """(K, H) the tools' predicted closure in [0, 1]."""

    def positions_obj_m(self, arm: str) -> np.ndarray:
        """(H, 3) the predicted jaw-midpoint positions p_{t+h} of ``arm``'s tool; :class:`ConfigError` when the
        checkpoint has no tool for it."""
        if arm not in self.tools_to_arms:
            raise ConfigError(f"Tool Flow: arm {arm!r} grasps at this decision state, but the checkpoint's tools are "
                              f"arms {self.tools_to_arms}; train Tool Flow on a dataset whose tools include {arm!r}")
        i = self.tools_to_arms.index(arm)
        return np.asarray(self.queries_obj_m, np.float64)[i] + np.asarray(self.flow_m, np.float64)[i]


def predict_tool_flow(policy, ds: SimDecisionState, *, samples: int, seed: int,
                      noise_scale: float = 1.0) -> ToolFlowPrediction:
    """The Tool Flow generator of ``policy`` (a :class:`flowkit.deploy.tool_flow_policy.ToolFlowPolicy`) at one
    decision state: queries = the jaw midpoints of its tools' arms at the decision frame
    (``ds.tool_midpoints_obj_m``), with the state's P_{t-1}, P_t (:meth:`ToolFlowPolicy.predict_tools`: the mean of
    ``samples`` samples drawn from ``seed``, as SurgFlow's is predicted). Raises :class:`InputError` for a missing or
    non-finite midpoint or a non-finite prediction."""
    arms = list(policy.tools_to_arms)
    missing = [a for a in arms if a not in ds.tool_midpoints_obj_m]
    if missing:
        raise InputError(f"Tool Flow: the decision state ({ds.state.task}, seed {ds.state.episode}) has no jaw "
                         f"midpoint of arms {missing} (it has {sorted(ds.tool_midpoints_obj_m)})")
    q = np.stack([np.asarray(ds.tool_midpoints_obj_m[a], np.float64).reshape(3) for a in arms])
    if not np.isfinite(q).all():
        raise InputError(f"Tool Flow: a jaw midpoint of arms {arms} is not finite at the decision state "
                         f"({ds.state.task}, seed {ds.state.episode}, frame {ds.state.frame})")
    flow, closure = policy.predict_tools(ds.observation, q, seed=seed, samples=samples, noise_scale=noise_scale)
    return ToolFlowPrediction(tools_to_arms=arms, queries_obj_m=q, flow_m=flow, closure=closure)


def tool_flow_predictions(deploy_cfg, states: list[SimDecisionState], seed: int) -> list[ToolFlowPrediction]:
    """:func:`predict_tool_flow` at each of one seed's decision states, the checkpoint ``deploy_cfg.checkpoint``
    checked as ``flowkit deploy --policy tool_flow`` checks it (a Tool Flow generator whose tools include the task's
    active arms); state i samples from ``seed * 100003 + i`` (SurgFlow's seeds), ``deploy_cfg.model_samples``
    samples each."""
    from dataclasses import replace

    from flowkit.deploy.policy import build_policy

    pol = build_policy("tool_flow", replace(deploy_cfg, policy="tool_flow"), seed)
    return [predict_tool_flow(pol, s, samples=deploy_cfg.model_samples, seed=seed * 100_003 + i,
                              noise_scale=deploy_cfg.model_noise_scale)
            for i, s in enumerate(states)]


def tool_flow_selection(ds: SimDecisionState, prediction: ToolFlowPrediction, *,
                        threshold: float = TOOL_CLOSURE_THRESHOLD) -> GraspSelection:
    """Tool Flow's grasp point(s) at one decision state and their error (module docstring).

    The arms considered: the one that grasps at the state (``ds.state.arm``; the receiver in needle_handover, the
    paper's "only the grasping arm in needle phases"), and for bimanual_reveal, where every rule proposes two points
    (:func:`flowkit.train.evaluation.grasp_proposals`), also the checkpoint's other tool, the grasping arm's first.
    Each: :func:`flowkit.train.metrics.tool_flow_decision_grasp_point` over the state's valid object queries (the
    candidates of every rule); the error is the nearest point's (:func:`grasp_point_error_mm`).

    ``detail`` (kept in the grasp log): ``tool_flow: {arms, steps, closing, jaw_to_truth_mm}``, per proposal the
    horizon index of the chosen step and whether a closing was predicted (False: the closest-approach fallback),
    and the grasping arm's jaw midpoint's distance to the true grasp point at the decision frame (what the tool
    already knows there)."""
    arms = [ds.state.arm]
    if grasp_proposals(ds.state.task) == 2:
        arms += [a for a in prediction.tools_to_arms if a != ds.state.arm][:1]
    q = _valid_queries(ds)
    used, pts, steps, closing = [], [], [], []
    for arm in arms:
        found = tool_flow_decision_grasp_point(prediction.positions_obj_m(arm),
                                               prediction.closure[prediction.tools_to_arms.index(arm)], q,
                                               threshold=threshold)
        if found is not None:  # None: no valid query at all (then every rule has NaN here)
            used.append(arm)
            pts.append(found[1])
            steps.append(found[0])
            closing.append(found[2])
    points = np.asarray(pts, np.float64).reshape(-1, 3)
    jaw = ds.tool_midpoints_obj_m.get(ds.state.arm)
    jaw_mm = (float(1000.0 * np.linalg.norm(np.asarray(jaw, np.float64) - ds.state.grasp_point_m))
              if jaw is not None else None)
    return GraspSelection(points_obj_m=points, error_mm=float(grasp_point_error_mm(ds.state, points)),
                          detail={"tool_flow": {"arms": used, "steps": steps, "closing": closing,
                                                "jaw_to_truth_mm": jaw_mm}})


def _mm(x_m: np.ndarray) -> list:
    return np.round(1000.0 * np.asarray(x_m, np.float64), LOG_DECIMALS_MM).tolist()


def grasp_log_fields(ds: SimDecisionState, sel: GraspSelection) -> dict:
    """What ``OUT/grasp.jsonl`` keeps of one method at one decision state besides its error, all object frame,
    millimetres rounded to 0.1 mm: ``points_obj_mm`` (n x 3, the selected points), ``truth_obj_mm`` (3, the
    simulator's grasp point) and ``queries_obj_mm`` (K' x 3, the valid queries), from which
    :func:`flowkit.eval.figures.grasp_strip_figure` draws the state."""
    q = np.asarray(ds.observation.queries_obj_m, np.float64)[np.asarray(ds.observation.query_valid, bool)]
    return {"points_obj_mm": _mm(sel.points_obj_m), "truth_obj_mm": _mm(ds.state.grasp_point_m),
            "queries_obj_mm": _mm(q[np.isfinite(q).all(axis=1)])}


def state_points(records: dict[str, dict]) -> dict:
    """The drawable part of one decision state from its grasp-log records ``{method: state record}``:
    ``queries_obj_mm`` and ``truth_obj_mm`` (from the first record that has them) and ``points_obj_mm``
    {method: n x 3}; ``{}`` for records written before the log kept points (the strip figure skips the state)."""
    with_q = [r for r in records.values() if r.get("queries_obj_mm") is not None and r.get("truth_obj_mm") is not None]
    if not with_q:
        return {}
    return {"queries_obj_mm": with_q[0]["queries_obj_mm"], "truth_obj_mm": with_q[0]["truth_obj_mm"],
            "points_obj_mm": {m: r["points_obj_mm"] for m, r in records.items() if r.get("points_obj_mm") is not None}}
