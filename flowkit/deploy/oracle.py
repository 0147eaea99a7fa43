"""The oracle policy's contact flow: the true future of a scripted demonstration, aligned to the rollout.

``--policy oracle`` replaces the generator, and nothing else, by the truth: for the same seed (so the same scene,
camera and lighting), the task's scripted expert is run once without rendering, and its ground truth gives, for
every simulator point, the future position and the contact through the same Eqs. (3)-(4) the extraction uses
(true jaw midpoints and closure, every point visible). At each replanning the oracle answers, for the perceived
queries Q_t, in exactly the representation the generator outputs: flow (K, H, 3) and contact (K, H).

Alignment. A closed loop does not run on the demonstration's clock: its approach takes its own time, and an
object-centric observation cannot tell how long the expert idled. The oracle keeps a demonstration clock tau:

* it advances by the frames the rollout executed since the last prediction (frames spent reaching a grasp do
  not count: when the rollout has just grasped, the clock resumes at that grasp's onset);
* it never passes the next grasp onset of the demonstration (the frame at which one more arm holds the object)
  until the rollout holds the object with as many arms: while it waits, the flow targets stay at the onset state
  (the object waits for the grasp) while the contact is read ahead, so the upcoming grasp stays visible;
* stretches in which nothing observable happens (the demonstration's object moves less than ``idle_motion_m`` and
  its contact changes less than ``idle_contact``) are skipped, up to half a horizon before the next onset (the
  expert's approach from its home pose is not part of the object's contact flow).

Flow of query i at step h: ``X_demo[tau + h, j] - X_now[j]``, with j the simulator point nearest to the perceived
query when it was first valid (true correspondence, kept: a query is a tracked point) and X_now the true current
positions: the true displacement to where the
demonstration has that point, so the oracle also corrects drift. Contact: the demonstration's filtered contact of
point j at ``tau + h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from flowkit.etl.stages.contact import ContactFilteredConfig, contact_evidence, contact_filter


@dataclass(frozen=True)
class DemoTruth:
    """A scripted demonstration's ground truth, world frame. T frames, M simulator points, A arms."""

    points_world_m: np.ndarray  # (T, M, 3)
    contact: np.ndarray  # (T, M) filtered contact, Eqs. (3)-(4) on true inputs, max over arms
    holding_count: np.ndarray  # (T,) number of arms holding the object
    success: bool
    reason: str

    @property
    def num_frames(self) -> int:
        """T."""
        return self.points_world_m.shape[0]

    def onsets(self) -> list[int]:
        """Frames at which one more arm holds the object than at the frame before (grasp onsets)."""
        n = self.holding_count
        return [int(t) for t in range(1, len(n)) if n[t] > n[t - 1]]


def true_contact(points_world_m: np.ndarray, jaw_points_world_m: np.ndarray, jaw_closed: np.ndarray,
                 config: ContactFilteredConfig | None = None) -> np.ndarray:
    """(T, M) contact of every simulator point by Eqs. (3)-(4) on true inputs, the maximum over arms.

    Args:
        points_world_m: (T, M, 3) true point trajectories.
        jaw_points_world_m: (T, A, 3, 3) tip a, tip b, pivot per arm (``EpisodeData.jaw_points_world_m``).
        jaw_closed: (T, A) bool.
        config: the contact stage's parameters (defaults: the extraction's).
    """
    cfg = config or ContactFilteredConfig()
    T, M, _ = points_world_m.shape
    vis = np.ones((T, M), bool)
    out = np.zeros((T, M))
    for a in range(jaw_points_world_m.shape[1]):
        tips = jaw_points_world_m[:, a]
        mid = 0.5 * (tips[:, 2] + 0.5 * (tips[:, 0] + tips[:, 1]))  # Arm.jaw_midpoint_world
        e = contact_evidence(points_world_m, mid, d_prox_m=cfg.d_prox_mm * 1e-3, lambda_m=cfg.lambda_mm * 1e-3)
        out = np.maximum(out, contact_filter(e, jaw_closed[:, a], vis, alpha=cfg.alpha, gamma=cfg.gamma))
    return out.astype(np.float32)


class OracleContactFlow:
    """True future contact flow of one seed's demonstration, aligned to a rollout (module docstring)."""

    def __init__(self, demo: DemoTruth, horizon: int, *, idle_motion_m: float = 5e-4, idle_contact: float = 0.05):
        self.demo = demo
        self.horizon = int(horizon)
        self.idle_motion_m = idle_motion_m
        self.idle_contact = idle_contact
        self._onsets = demo.onsets()
        self.tau = 0
        self._holding = 0
        self._idx: np.ndarray | None = None

    def reset(self) -> None:
        """Back to the demonstration's first frame."""
        self.tau = 0
        self._holding = 0
        self._idx = None

    def _next_onset(self, holding: int) -> int | None:
        return self._onsets[holding] if holding < len(self._onsets) else None

    def _skip_idle(self, limit: int) -> None:
        d = self.demo
        while self.tau < limit:
            nxt = self.tau + 1
            moved = float(np.max(np.linalg.norm(d.points_world_m[nxt] - d.points_world_m[self.tau], axis=1)))
            dc = float(np.max(np.abs(d.contact[nxt] - d.contact[self.tau])))
            if moved > self.idle_motion_m or dc > self.idle_contact:
                break
            self.tau = nxt

    def advance(self, frames: int, holding: int) -> None:
        """Move the clock by ``frames`` executed frames, given how many arms hold the object in the rollout.

        When the rollout has just grasped (more arms hold than at the previous call), the frames it executed were
        spent reaching the grasp while the clock waited at the onset: the clock resumes at that onset.
        """
        if holding > self._holding:
            self.tau = max(self.tau, self._onsets[min(holding, len(self._onsets)) - 1]) if self._onsets else self.tau
            frames = 0
        self._holding = holding
        onset = self._next_onset(holding)
        cap = self.demo.num_frames - 1 if onset is None else onset
        self.tau = min(self.tau + int(frames), cap)
        if onset is not None:
            self._skip_idle(max(onset - self.horizon // 2, 0))

    def correspondence(self, queries_world_m: np.ndarray, points_now_world_m: np.ndarray,
                       valid: np.ndarray | None = None) -> np.ndarray:
        """(K,) simulator point of each query: the one nearest it when it is first valid, then kept.

        A query is a tracked point: its identity is fixed where it was sampled, while its perceived position may
        later drift or be held at a stale value while hidden; the truth of *that* point is what the oracle answers.
        """
        q = np.asarray(queries_world_m, float)
        ok = np.ones(len(q), bool) if valid is None else np.asarray(valid, bool)
        if self._idx is None or len(self._idx) != len(q):
            self._idx = np.full(len(q), -1, dtype=np.int64)
        new = ok & (self._idx < 0)
        if new.any():
            self._idx[new] = cKDTree(points_now_world_m).query(q[new])[1]
        out = self._idx.copy()
        unset = out < 0
        if unset.any():  # never valid yet (padding): nearest now, not kept
            out[unset] = cKDTree(points_now_world_m).query(q[unset])[1]
        return out

    def predict(self, queries_world_m: np.ndarray, points_now_world_m: np.ndarray, holding: int,
                valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """flow (K, H, 3) metres (world axes = object-frame axes) and contact (K, H) for the perceived queries."""
        d = self.demo
        onset = self._next_onset(holding)
        last = d.num_frames - 1
        idx = self.correspondence(queries_world_m, points_now_world_m, valid)
        steps = self.tau + np.arange(1, self.horizon + 1)
        pos_t = np.minimum(steps, last if onset is None else onset)
        con_t = np.minimum(steps, last)
        future = d.points_world_m[pos_t][:, idx]  # (H, K, 3)
        flow = (future - points_now_world_m[idx][None]).transpose(1, 0, 2)
        contact = d.contact[con_t][:, idx].T
        return flow.astype(np.float32), np.clip(contact, 0.0, 1.0).astype(np.float32)


def demo_truth(cfg, seed: int) -> DemoTruth:
    """Run the scripted expert of ``cfg.task`` on ``seed`` without rendering and keep its ground truth.

    The scene, camera jitter and lighting come from the same seeded stream as the rollout's, so the
    demonstration starts from exactly the rollout's initial state.
    """
    from flowkit.sim.episode import run_episode

    data = run_episode(cfg.episode_config(seed, render=False))
    held = data.contact.any(axis=1)  # (T, A): GT contact exists only while a closed jaw holds the object
    contact = true_contact(data.tracks_world_m.astype(np.float64), data.jaw_points_world_m.astype(np.float64),
                           data.jaw_closed)
    return DemoTruth(points_world_m=data.tracks_world_m.astype(np.float64), contact=contact,
                     holding_count=held.sum(axis=1), success=data.outcome.success, reason=data.outcome.reason)
