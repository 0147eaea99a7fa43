"""Grasp-point accuracy at decision states drawn in simulation from the evaluation seeds (Table II).

A decision state is the onset of an arm's first true grasp in the scripted demonstration of an evaluation seed
(:func:`flowkit.train.evaluation.grasp_onsets`: one per arm for bimanual_reveal, the receiver's for
needle_handover). Its observation P_{t-1}, P_t, Q_t is built by the deploy's true perception
(``flowkit.deploy.rollout._TruePerception``: object frame at the centroid of the points visible at frame 0, K
queries by FPS, their true tracks and visibility, N cloud points) from the rendered demonstration, so a model sees
what ``flowkit deploy --perception true`` gives it; the simulator's grasp point is the truth. Each method's grasp
point then comes from :func:`flowkit.train.evaluation.grasp_selections` (``select_grasp_points`` with the paper's
rules; Euclidean error for tissue, along the needle arc for needles), so this module adds only the sampling of
states and what the grasp log keeps of each (:func:`grasp_log_fields`: the points the strip figure draws); the
statistics are :func:`flowkit.train.metrics.grasp_point_summary`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from flowkit.train.evaluation import (
    NEEDLE_TASKS,
    DecisionState,
    grasp_onsets,
    grasp_selections,
)
from flowkit.train.metrics import fit_circle

__all__ = ["GraspSelection", "SimDecisionState", "grasp_log_fields", "method_grasp_error", "method_grasp_selection",
           "sim_decision_states", "state_points"]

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


def sim_decision_states(deploy_cfg, seed: int) -> tuple[list[SimDecisionState], str]:
    """The decision states of one evaluation seed's scripted demonstration and a note ('' when there are some).

    Args:
        deploy_cfg: a :class:`flowkit.deploy.config.DeployConfig` of the task and robot (its ``num_queries``,
            ``num_points`` and ``resolution`` are used).
    """
    from flowkit.deploy.rollout import _TruePerception
    from flowkit.sim.episode import run_episode

    data = run_episode(deploy_cfg.episode_config(seed, render=True))
    task = deploy_cfg.task
    tracks = np.asarray(data.tracks_world_m, np.float64)
    vis = (np.asarray(data.track_visible, bool) if data.track_visible is not None
           else np.ones(tracks.shape[:2], bool))
    out: list[SimDecisionState] = []
    for arm, t in grasp_onsets(data.contact, list(data.arm_names), task):
        gp = data.grasp_points_world_m.get(arm)
        if gp is None:
            continue
        perc = _TruePerception(deploy_cfg.num_queries, deploy_cfg.num_points, seed)
        # The first call fixes the object frame and the queries at frame 0, as in a rollout.
        perc.observe(SimpleNamespace(object_history_world_m=[tracks[0]], object_visible_history=[vis[0]]))
        obs = perc.observe(SimpleNamespace(object_history_world_m=list(tracks[: t + 1]),
                                           object_visible_history=list(vis[: t + 1])))
        origin = np.asarray(obs.origin_world_m, np.float64)
        circle = fit_circle(tracks[t] - origin) if task in NEEDLE_TASKS else None
        state = DecisionState(episode=seed, row=-1, frame=t, arm=arm, task=task,
                              grasp_point_m=np.asarray(gp, np.float64) - origin, needle_circle=circle)
        out.append(SimDecisionState(state=state, observation=obs, points_world_m=tracks[t]))
    note = "" if out else f"seed {seed}: the scripted demonstration has no grasp ({data.outcome.reason})"
    return out, note


@dataclass
class GraspSelection:
    """One grasp rule's choice at one decision state."""

    points_obj_m: np.ndarray
    """(n, 3) selected grasp points, metres, object frame (n = 2 for bimanual_reveal; 0 rows: no usable query)."""
    error_mm: float
    """Error of the nearest selected point (NaN without one)."""


def _inputs(ds: SimDecisionState, prediction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.asarray(ds.observation.queries_obj_m, np.float64)
    q = np.where(np.asarray(ds.observation.query_valid, bool)[:, None], q, np.nan)
    if prediction is None:
        flow, contact = np.zeros((len(q), 1, 3)), np.zeros((len(q), 1))
    else:
        flow, contact = np.asarray(prediction.flow_m, np.float64), np.asarray(prediction.contact, np.float64)
    return q, flow, contact


def method_grasp_selection(rule: str, ds: SimDecisionState, prediction, *, seed: int, top_k: int) -> GraspSelection:
    """The grasp point(s) one rule selects at one decision state and their error; ``prediction`` is a
    :class:`ContactFlowPrediction` (None for ``random``, which reads no prediction)."""
    q, flow, contact = _inputs(ds, prediction)
    pts, err = grasp_selections(ds.state, q, flow, contact, seed=seed, top_k=top_k)[rule]
    return GraspSelection(points_obj_m=np.asarray(pts, np.float64).reshape(-1, 3), error_mm=float(err))


def method_grasp_error(rule: str, ds: SimDecisionState, prediction, *, seed: int, top_k: int) -> float:
    """Grasp-point error (mm) of one rule at one decision state (:func:`method_grasp_selection`'s error)."""
    return method_grasp_selection(rule, ds, prediction, seed=seed, top_k=top_k).error_mm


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
