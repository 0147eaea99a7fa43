"""Policies of the closed loop: what turns an observation into a contact-flow prediction for the controller.

A policy has ``reset()`` and ``predict(obs, state) -> ContactFlowPrediction`` (LeRobot's ``select_action`` split in
two: the prediction here, the action from :class:`flowkit.control.ContactFlowController`). Registered by name:
``model`` (the trained generator, :meth:`flowkit.model.Predictor.from_checkpoint`) and ``oracle`` (the true future
contact flow of the seed's scripted demonstration, :mod:`flowkit.deploy.oracle`). An *action policy*
(:class:`ActionPolicy`, ``dp3``: :mod:`flowkit.deploy.dp3_policy`; ``surgflow_idm``: :mod:`flowkit.deploy.idm_policy`;
``tool_flow``: :mod:`flowkit.deploy.tool_flow_policy`) has ``act`` instead of ``predict`` and commands the arms itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from flowkit.control.controller import ContactFlowPrediction, ControlChunk
from flowkit.errors import ConfigError, InputError


@dataclass
class Observation:
    """What the perception gives the policy at one replanning, canonical object frame, metres."""

    cloud_prev_obj_m: np.ndarray  # (N, 3) P_{t-1}
    cloud_obj_m: np.ndarray  # (N, 3) P_t
    queries_obj_m: np.ndarray  # (K, 3) Q_t
    query_valid: np.ndarray  # (K,) bool, real (not padding) and with a known position
    origin_world_m: np.ndarray  # (3,) origin of the object frame in the world
    query_visible: np.ndarray | None = None  # (K,) bool v_t (None: all visible)
    query_known: np.ndarray | None = None  # (K,) bool: seen at or before t (None: all known)
    cloud_count: int | None = None  # real points of P_t (rows beyond repeat them; None: all real)
    cloud_prev_count: int | None = None  # real points of P_{t-1}


@dataclass
class RolloutState:
    """Privileged simulator state a policy may read (only the oracle does)."""

    frames_elapsed: int
    """Recorded frames executed since the previous prediction."""
    holding: int
    """Arms holding the object now."""
    points_world_m: np.ndarray
    """(M, 3) true positions of the simulator's object points now."""
    jaw_angle_rad: dict[str, float] = field(default_factory=dict)
    """Arm name -> jaw opening angle now, radians (proprioception, read by action policies such as ``dp3``)."""


class Policy(Protocol):
    """A closed-loop policy: ``reset()`` then ``predict`` at every replanning."""

    name: str

    def reset(self) -> None: ...

    def predict(self, obs: Observation, state: RolloutState) -> ContactFlowPrediction: ...


class ActionPolicy(Protocol):
    """A policy that outputs the arms' motion itself (DP3): ``reset()`` then ``act`` at every replanning; the
    rollout executes its chunk without the contact-flow controller. ``arms``: every arm of the robot, in order."""

    name: str

    def reset(self) -> None: ...

    def act(self, obs: Observation, state: RolloutState, arms: list) -> ControlChunk: ...


class ModelPolicy:
    """The trained generator (Eq. 6-9): P_{t-1}, P_t, Q_t -> contact flow; one sample per replanning, seeded."""

    name = "model"

    def __init__(self, predictor, *, object_kind: str, seed: int = 0, euler_steps: int | None = None,
                 samples: int = 1, noise_scale: float = 1.0):
        self.predictor = predictor
        self.object_kind = object_kind
        self.seed = int(seed)
        self.euler_steps = euler_steps
        self.samples = int(samples)
        """Generator samples per replanning, averaged (1: one sample, the paper's setting)."""
        self.noise_scale = float(noise_scale)
        """Sampling temperature (:meth:`flowkit.model.Predictor.predict`'s ``noise_scale``; 1: the paper's)."""
        self._calls = 0

    @property
    def horizon(self) -> int:
        """H of the checkpoint."""
        return self.predictor.horizon

    def reset(self) -> None:
        """Restart the sample seeds."""
        self._calls = 0

    def predict(self, obs: Observation, state: RolloutState) -> ContactFlowPrediction:
        """One generator sample; a NaN anywhere raises :class:`InputError` (the rollout records the failure)."""
        f = (lambda a: None if a is None else np.asarray(a, dtype=np.float32))
        k = self.samples
        rep = (lambda a: a if k == 1 or a is None else np.repeat(np.asarray(a)[None], k, axis=0))
        flow, contact = self.predictor.predict(
            rep(obs.cloud_prev_obj_m), rep(obs.cloud_obj_m), obs.queries_obj_m, steps=self.euler_steps,
            seed=self.seed * 100_003 + self._calls, noise_scale=self.noise_scale, count_prev=obs.cloud_prev_count, count_now=obs.cloud_count,
            query_visible=rep(f(obs.query_visible)), query_known=rep(f(obs.query_known)))
        if k > 1:  # the mean of k samples: a steadier contact for gating and release
            flow, contact = flow.mean(axis=0), contact.mean(axis=0)
        self._calls += 1
        if not (np.isfinite(flow).all() and np.isfinite(contact).all()):
            raise InputError("model prediction holds NaN or inf (flow or contact); the checkpoint is unusable here")
        return ContactFlowPrediction(queries_m=obs.queries_obj_m, flow_m=flow, contact=contact,
                                     valid=obs.query_valid, cloud_m=obs.cloud_obj_m, object_kind=self.object_kind)


class OraclePolicy:
    """The true future contact flow (:class:`flowkit.deploy.oracle.OracleContactFlow`) for the perceived queries."""

    name = "oracle"

    def __init__(self, oracle, *, object_kind: str):
        self.oracle = oracle
        self.object_kind = object_kind

    @property
    def horizon(self) -> int:
        """H the oracle answers with."""
        return self.oracle.horizon

    def reset(self) -> None:
        """Back to the demonstration's start."""
        self.oracle.reset()

    def predict(self, obs: Observation, state: RolloutState) -> ContactFlowPrediction:
        """Advance the demonstration clock by the executed frames, then read the truth ahead."""
        self.oracle.advance(state.frames_elapsed, state.holding)
        q_world = obs.queries_obj_m + obs.origin_world_m
        flow, contact = self.oracle.predict(q_world, state.points_world_m, state.holding, obs.query_valid)
        return ContactFlowPrediction(queries_m=obs.queries_obj_m, flow_m=flow, contact=contact,
                                     valid=obs.query_valid, cloud_m=obs.cloud_obj_m, object_kind=self.object_kind)


#: name -> builder(config, seed) of a policy; a name registered twice raises.
_POLICIES: dict[str, Callable] = {}


def register_policy(name: str):
    """Decorator registering a policy builder ``(DeployConfig, seed) -> Policy`` under ``name``."""

    def deco(fn):
        if name in _POLICIES:
            raise ConfigError(f"policy {name!r} is already registered")
        _POLICIES[name] = fn
        return fn

    return deco


def available_policies() -> list[str]:
    """Sorted registered policy names."""
    return sorted(_POLICIES)


def build_policy(name: str, cfg, seed: int) -> Policy | ActionPolicy:
    """A fresh policy ``name`` for one rollout of ``seed``."""
    try:
        builder = _POLICIES[name]
    except KeyError:
        raise ConfigError(f"unknown policy {name!r}; choose one of {available_policies()}") from None
    return builder(cfg, seed)


def object_kind(task: str) -> str:
    """'tissue' for a deformable task's object, 'needle' for the rigid ones."""
    from flowkit.sim.tasks.base import get_task

    return "tissue" if get_task(task).deformable else "needle"


@register_policy("oracle")
def _oracle(cfg, seed: int) -> OraclePolicy:
    from flowkit.deploy.oracle import OracleContactFlow, demo_truth

    return OraclePolicy(OracleContactFlow(demo_truth(cfg, seed), cfg.horizon), object_kind=object_kind(cfg.task))


_PREDICTOR_CACHE: dict[str, object] = {}


@register_policy("model")
def _model(cfg, seed: int) -> ModelPolicy:
    from flowkit.model.predictor import Predictor

    if cfg.checkpoint is None:
        raise ConfigError("--policy model needs --checkpoint runs/NAME (a run folder of `flowkit train`)")
    key = str(Path(cfg.checkpoint).resolve())
    if key not in _PREDICTOR_CACHE:
        if Path(cfg.checkpoint).exists():  # a Tool Flow generator is refused (flowkit.train.tool_flow)
            from flowkit.train.tool_flow import require_generator_kind

            require_generator_kind(cfg.checkpoint, "contact_flow", policy=cfg.policy)
        _PREDICTOR_CACHE[key] = Predictor.from_checkpoint(cfg.checkpoint)
    return ModelPolicy(_PREDICTOR_CACHE[key], object_kind=object_kind(cfg.task), seed=seed,
                       samples=cfg.model_samples, noise_scale=cfg.model_noise_scale)


@register_policy("dp3")
def _dp3(cfg, seed: int):
    from flowkit.deploy.dp3_policy import build_dp3_policy

    return build_dp3_policy(cfg, seed)


@register_policy("surgflow_idm")
def _surgflow_idm(cfg, seed: int):
    from flowkit.deploy.idm_policy import build_idm_policy

    return build_idm_policy(cfg, seed)


@register_policy("tool_flow")
def _tool_flow(cfg, seed: int):
    from flowkit.deploy.tool_flow_policy import build_tool_flow_policy

    return build_tool_flow_policy(cfg, seed)
