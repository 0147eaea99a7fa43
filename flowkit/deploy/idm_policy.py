"""SurgFlow+IDM as a closed-loop *action policy*: the generator's contact flow, then an inverse dynamics model in
place of the contact-weighted optimiser (``flowkit deploy --policy surgflow_idm --checkpoint runs/idm``).

Two checkpoints drive it: the IDM run (``flowkit train DS --config idm_cpu --generator runs/surgflow``) and the
SurgFlow generator it records in its checkpoint (``meta['generator']``), so one ``--checkpoint`` names both. At each
replanning the generator predicts the contact flow of the perceived queries (exactly the ``model`` policy's
prediction, :class:`flowkit.deploy.policy.ModelPolicy`), the IDM (:mod:`flowkit.model.idm`) maps it with the live
proprio state (:func:`flowkit.deploy.dp3_policy.live_state`, ``observation.state``'s layout) to H_a actions, and
the first ``n_act`` are executed as waypoints one recorded frame apart; a jaw closes when the predicted jaw angle
falls below the checkpoint's threshold and opens above it, as DP3's (:meth:`DP3Policy.chunk_of`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from flowkit.control.controller import ArmObservation, ControlChunk
from flowkit.deploy.dp3_policy import (
    PER_ARM,
    DP3Policy,
    baseline_checkpoint_meta,
    cached_checkpoint,
    check_task_and_arms,
)
from flowkit.errors import InputError


class IDMPolicy(DP3Policy):
    """The generator's contact flow -> the IDM's action chunk; deterministic given the generator's seeded noise."""

    name = "surgflow_idm"

    def __init__(self, checkpoint, flow_policy, *, n_active: int | None = None):
        """``checkpoint``: an :class:`~flowkit.train.idm.IDMCheckpoint`; ``flow_policy``: the generator's
        :class:`~flowkit.deploy.policy.ModelPolicy` (seeded per rollout)."""
        self.flow_policy = flow_policy
        super().__init__(checkpoint, seed=flow_policy.seed, n_active=n_active)

    def reset(self) -> None:
        """A new episode: restart the generator's seeds, the quaternion signs and the jaw commands."""
        super().reset()
        self.flow_policy.reset()

    def act(self, obs, state, arms: Sequence[ArmObservation]) -> ControlChunk:
        """One replanning: the generator's contact flow Y_t, the IDM's chunk from (s_t, Y_t), its first ``n_act``.

        Args:
            obs: :class:`flowkit.deploy.policy.Observation` (clouds, queries and their validity).
            state: :class:`flowkit.deploy.policy.RolloutState`; ``jaw_angle_rad`` gives each arm's jaw angle.
            arms: every arm of the robot, in the dataset's order (object frame).
        """
        pred = self.flow_policy.predict(obs, state)  # flow (K, H, 3) m, contact (K, H); raises on NaN
        s = self.state_of(arms, [float(state.jaw_angle_rad[a.name]) for a in arms])
        t = (lambda a: torch.from_numpy(np.asarray(a, dtype=np.float32))[None])
        chunk = self.model.actions(t(s), t(obs.queries_obj_m), t(pred.flow_m), t(np.clip(pred.contact, 0, 1)),
                                   t(np.asarray(obs.query_valid, dtype=np.float32)))[0].numpy().astype(np.float64)
        if not np.isfinite(chunk).all():
            raise InputError("surgflow_idm prediction holds NaN or inf; the IDM checkpoint is unusable here")
        per = chunk.reshape(len(chunk), -1, PER_ARM)
        per[..., 3:7] /= np.linalg.norm(per[..., 3:7], axis=-1, keepdims=True).clip(min=1e-9)  # state + delta
        out = self.chunk_of(per.reshape(len(chunk), -1)[: self.model.cfg.n_act], arms)
        for name, wps in out.waypoints.items():
            out.waypoints[name] = [dataclasses.replace(w, label=self.name) for w in wps]
        return out


def _generator_of(ckpt: Path, meta: dict) -> Path:
    gen = Path(str(meta.get("generator", "")))
    if not str(meta.get("generator", "")) or not gen.exists():
        raise InputError(f"{ckpt}: the IDM pairs with generator {str(gen)!r}, which does not exist; retrain the IDM "
                         "with `flowkit train DS --config idm_cpu --generator runs/surgflow --out runs/idm`")
    return gen


def check_idm_checkpoint(cfg) -> None:
    """Refuse an IDM run that cannot drive ``cfg`` (a :class:`DeployConfig`): missing or not an IDM checkpoint,
    trained on another task or on a robot with another number of arms (state size), paired with a generator that
    is missing, that deploy's own checks refuse (K, N, task) or whose H is not the IDM's. Raises
    :class:`InputError` naming the checkpoint, the field and the fix."""
    from flowkit.deploy.run import check_checkpoint
    from flowkit.model.checkpoint import read_model_config, resolve_checkpoint
    from flowkit.train.idm import read_idm_meta

    ckpt, meta = baseline_checkpoint_meta(
        cfg, read_idm_meta, needs="--policy surgflow_idm needs --checkpoint runs/NAME (a run folder of `flowkit "
        "train DS --config idm_cpu --generator runs/surgflow`)", train_on_dataset="train the IDM on it with "
        "`flowkit train {path} --config idm_cpu --generator runs/surgflow --out runs/idm` and pass runs/idm")
    check_task_and_arms(cfg, ckpt, meta, "an IDM")
    gen = _generator_of(ckpt, meta)
    h = int(read_model_config(resolve_checkpoint(gen)).horizon)
    if h != int(meta["flow_horizon"]):
        raise InputError(f"{ckpt}: trained on contact flow over H = {meta['flow_horizon']}, but its generator {gen} "
                         f"predicts H = {h}; retrain the IDM with --generator set to a generator of H = "
                         f"{meta['flow_horizon']}")
    check_checkpoint(dataclasses.replace(cfg, policy="model", checkpoint=gen))


_CACHE: dict[str, tuple] = {}


def build_idm_policy(cfg, seed: int) -> IDMPolicy:
    """The ``surgflow_idm`` policy of a :class:`DeployConfig` (both checkpoints loaded once per process)."""
    from flowkit.deploy.policy import ModelPolicy, object_kind
    from flowkit.model.predictor import Predictor
    from flowkit.sim.tasks.base import get_task
    from flowkit.train.idm import load_idm_checkpoint

    def load(path) -> tuple:
        idm = load_idm_checkpoint(path)
        return idm, Predictor.from_checkpoint(_generator_of(idm.path, idm.meta))

    idm, predictor = cached_checkpoint(_CACHE, cfg, load, "--policy surgflow_idm needs --checkpoint runs/NAME "
                                       "(an IDM run folder)")
    flow = ModelPolicy(predictor, object_kind=object_kind(cfg.task), seed=seed, samples=cfg.model_samples)
    return IDMPolicy(idm, flow, n_active=get_task(cfg.task).n_active_arms)
