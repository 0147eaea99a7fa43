"""The Object Flow baseline's policy (the paper's "Object Flow (w/o contact)"): a generator trained without
contact, grasping where its predicted flow is largest, with SurgFlow's optimiser.

It is the ``model`` policy of :mod:`flowkit.deploy.policy` (same predictor, same seeds) whose contact output is
replaced, before the controller sees it, by a pseudo-contact made from the flow alone: 1 on the queries within the
controller's ``cluster_radius_m`` of the Max Flow grasp point(s) (:func:`flowkit.train.metrics.select_grasp_points`,
two for bimanual_reveal), at every horizon step, 0 elsewhere. The controller's gating, clustering and Eqs. 10-11
then run unchanged. Without a contact signal there is no release criterion (the contact never falls), which is why
the paper marks needle_handover inapplicable for it.
"""

from __future__ import annotations

import numpy as np

from flowkit.control.controller import ContactFlowPrediction
from flowkit.deploy.policy import Observation, RolloutState, build_policy, register_policy
from flowkit.train.evaluation import TWO_CONTACT_TASKS
from flowkit.train.metrics import MAX_FLOW_TOP_K, select_grasp_points


def flow_contact(queries_m: np.ndarray, flow_m: np.ndarray, valid: np.ndarray, *, n_points: int,
                 radius_m: float, top_k: int = MAX_FLOW_TOP_K) -> np.ndarray:
    """(K, H) pseudo-contact of an Object Flow prediction (module docstring).

    Args:
        queries_m: (K, 3) Q_t, metres, object frame.  flow_m: (K, H, 3) predicted displacements, metres.
        valid: (K,) bool, queries that may be chosen.
        n_points: grasp points (2 for bimanual_reveal).  radius_m: the controller's cluster radius.
    """
    q = np.where(np.asarray(valid, bool)[:, None], np.asarray(queries_m, np.float64), np.nan)
    pts = select_grasp_points("max_flow", q, flow_m, np.zeros(flow_m.shape[:2]), n_points=n_points, top_k=top_k)
    c = np.zeros(flow_m.shape[:2], np.float32)
    if len(pts) == 0:
        return c
    d = np.linalg.norm(np.nan_to_num(q, nan=np.inf)[:, None] - pts[None], axis=-1)  # (K, n)
    near = (d <= radius_m).any(axis=1)
    near[np.argmin(d, axis=0)] = True  # at least the nearest query of each grasp point
    c[near & np.asarray(valid, bool)] = 1.0
    return c


class ObjectFlowPolicy:
    """The ``model`` policy with :func:`flow_contact` in place of the predicted contact."""

    name = "object_flow"

    def __init__(self, inner, *, n_points: int, radius_m: float):
        self.inner = inner
        self.n_points = n_points
        self.radius_m = radius_m

    @property
    def horizon(self) -> int:
        """H of the checkpoint."""
        return self.inner.horizon

    def reset(self) -> None:
        """Restart the sample seeds."""
        self.inner.reset()

    def predict(self, obs: Observation, state: RolloutState) -> ContactFlowPrediction:
        """The generator's flow with the pseudo-contact of its largest predicted motion."""
        p = self.inner.predict(obs, state)
        c = flow_contact(p.queries_m, p.flow_m, p.valid, n_points=self.n_points, radius_m=self.radius_m)
        return ContactFlowPrediction(queries_m=p.queries_m, flow_m=p.flow_m, contact=c, valid=p.valid,
                                     cloud_m=p.cloud_m, object_kind=p.object_kind)


@register_policy("object_flow")
def _object_flow(cfg, seed: int) -> ObjectFlowPolicy:
    n = 2 if cfg.task in TWO_CONTACT_TASKS else 1
    return ObjectFlowPolicy(build_policy("model", cfg, seed), n_points=n, radius_m=cfg.controller.cluster_radius_m)
