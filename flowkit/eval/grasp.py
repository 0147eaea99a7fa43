"""Grasp-point accuracy at decision states drawn in simulation from the evaluation seeds (Table II).

A decision state is the onset of an arm's first true grasp in the scripted demonstration of an evaluation seed
(:func:`flowkit.train.evaluation.grasp_onsets`: one per arm for bimanual_reveal, the receiver's for
needle_handover). Its observation P_{t-1}, P_t, Q_t is built by the deploy's true perception
(``flowkit.deploy.rollout._TruePerception``: object frame at the centroid of the points visible at frame 0, K
queries by FPS, their true tracks and visibility, N cloud points) from the rendered demonstration, so a model sees
what ``flowkit deploy --perception true`` gives it; the simulator's grasp point is the truth. Each method's grasp
point then comes from :func:`flowkit.train.evaluation.grasp_errors` (``select_grasp_points`` with the paper's
rules; Euclidean error for tissue, along the needle arc for needles), so this module adds only the sampling of
states; the statistics are :func:`flowkit.train.metrics.grasp_point_summary`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from flowkit.train.evaluation import (
    NEEDLE_TASKS,
    DecisionState,
    grasp_errors,
    grasp_onsets,
)
from flowkit.train.metrics import fit_circle

__all__ = ["SimDecisionState", "method_grasp_error", "sim_decision_states"]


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


def method_grasp_error(rule: str, ds: SimDecisionState, prediction, *, seed: int, top_k: int) -> float:
    """Grasp-point error (mm) of one rule at one decision state; ``prediction`` is a
    :class:`ContactFlowPrediction` (None for ``random``, which reads no prediction)."""
    q = np.asarray(ds.observation.queries_obj_m, np.float64)
    q = np.where(np.asarray(ds.observation.query_valid, bool)[:, None], q, np.nan)
    if prediction is None:
        flow, contact = np.zeros((len(q), 1, 3)), np.zeros((len(q), 1))
    else:
        flow, contact = np.asarray(prediction.flow_m, np.float64), np.asarray(prediction.contact, np.float64)
    return float(grasp_errors(ds.state, q, flow, contact, seed=seed, top_k=top_k)[rule])
