"""The DP3 baseline as a closed-loop *action policy*: it outputs tip poses directly, with no contact flow and no
controller (``flowkit deploy --policy dp3 --checkpoint runs/dp3``).

An action policy has ``reset()`` and ``act(obs, state, arms) -> ControlChunk``; the rollout's driver
(:mod:`flowkit.deploy.rollout`) calls it in place of ``predict`` + :class:`~flowkit.control.ContactFlowController`
and executes the chunk the same way. At each replanning DP3 gets the object cloud P_t (the N rows it was trained
on) (its M rows by :func:`flowkit.model.dp3.downsample_cloud`, as in training) and the proprioceptive state of every arm in the dataset's layout (:func:`live_state`, the same rule as
:func:`flowkit.dataset.writer.action_state`), samples a chunk of H_a actions by DDIM, and executes the first
``n_act`` as waypoints one recorded frame (1 / fps) apart. A jaw closes when the predicted jaw angle falls below the
checkpoint's threshold for that arm and opens when it rises above it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from flowkit.control.controller import ArmDecision, ArmObservation, ControlChunk, Waypoint
from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.model.dp3 import downsample_cloud

PER_ARM = len(keys.STATE_NAMES_PER_ARM)


def live_state(arms: Sequence[ArmObservation], jaw_angle_rad: Sequence[float],
               prev_quat: np.ndarray | None = None) -> np.ndarray:
    """(8 * n_arms,) float32 state of the live arms, per arm ``x, y, z`` (m, object frame), ``qx, qy, qz, qw``,
    ``jaw`` (rad): ``observation.state``'s layout. ``prev_quat`` (n_arms, 4): the previous call's quaternions, whose
    sign is kept (the dataset keeps quaternion signs continuous over an episode from its first frame)."""
    from scipy.spatial.transform import Rotation

    T = np.stack([np.asarray(a.T_obj_tip, dtype=np.float64) for a in arms])  # (A, 4, 4)
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    if prev_quat is not None:
        flip = np.sum(quat * prev_quat, axis=-1) < 0
        quat[flip] *= -1
    jaw = np.asarray(jaw_angle_rad, dtype=np.float64).reshape(-1, 1)
    return np.concatenate([T[:, :3, 3], quat, jaw], axis=-1).reshape(-1).astype(np.float32)


class DP3Policy:
    """DP3 (:mod:`flowkit.model.dp3`) driving the arms' tip poses and jaws; seeded DDIM noise per replanning."""

    name = "dp3"

    def __init__(self, checkpoint, *, seed: int = 0, n_active: int | None = None):
        self.ckpt = checkpoint
        self.model = checkpoint.model
        self.meta = checkpoint.meta
        self.seed = int(seed)
        self.n_active = n_active
        """Arms commanded: the first ``n_active`` of those given to :meth:`act` (None: all)."""
        self.reset()

    @property
    def horizon(self) -> int:
        """H_a of the checkpoint."""
        return int(self.model.cfg.horizon)

    def reset(self) -> None:
        """A new episode: restart the noise seeds, the quaternion signs and the jaw commands."""
        self._calls = 0
        self._prev_quat: np.ndarray | None = None
        self._jaw_closed: dict[str, bool] = {}

    def state_of(self, arms: Sequence[ArmObservation], jaw_angle_rad: Sequence[float]) -> np.ndarray:
        """The model's input state for ``arms`` (all the robot's arms, in the dataset's order)."""
        if PER_ARM * len(arms) != int(self.meta["state_dim"]):
            raise InputError(f"{self.ckpt.path}: trained with state size {self.meta['state_dim']} "
                             f"({self.meta['n_arms']} arms) but the robot has {len(arms)} arms")
        s = live_state(arms, jaw_angle_rad, self._prev_quat)
        self._prev_quat = s.reshape(-1, PER_ARM)[:, 3:7].astype(np.float64)
        return s

    def act(self, obs, state, arms: Sequence[ArmObservation]) -> ControlChunk:
        """One replanning: a DDIM sample of the chunk from (P_t, s_t), its first ``n_act`` actions as waypoints.

        Args:
            obs: :class:`flowkit.deploy.policy.Observation` (``cloud_obj_m`` (N, 3), ``cloud_count``).
            state: :class:`flowkit.deploy.policy.RolloutState`; ``jaw_angle_rad`` gives each arm's jaw angle.
            arms: every arm of the robot, in the dataset's order (object frame).
        """
        n = int(self.meta["num_points"])
        cloud = np.asarray(obs.cloud_obj_m, dtype=np.float32)
        if cloud.shape != (n, 3):
            raise InputError(f"{self.ckpt.path}: trained on clouds of N = {n} points, got {cloud.shape}; deploy "
                             f"with --set pointclouds.num_points={n} (online) or DeployConfig.num_points = {n}")
        cloud, count = downsample_cloud(cloud, obs.cloud_count if obs.cloud_count is not None else n,
                                        self.model.cfg.num_points)
        jaws = [float(state.jaw_angle_rad[a.name]) for a in arms]
        s = self.state_of(arms, jaws)
        gen = torch.Generator().manual_seed(self.seed * 100_003 + self._calls)
        self._calls += 1
        chunk = self.model.sample(torch.from_numpy(cloud)[None], torch.tensor([int(count)]),
                                  torch.from_numpy(s)[None], generator=gen)[0].numpy().astype(np.float64)
        if not np.isfinite(chunk).all():
            raise InputError("dp3 prediction holds NaN or inf; the checkpoint is unusable here")
        return self.chunk_of(chunk[: self.model.cfg.n_act], arms)

    def chunk_of(self, actions: np.ndarray, arms: Sequence[ArmObservation]) -> ControlChunk:
        """(n, 8 * n_arms) raw actions -> waypoints (one frame apart) and jaw commands for the commanded arms."""
        from scipy.spatial.transform import Rotation

        dt = 1.0 / float(self.meta["fps"])
        thr = self.meta["jaw_closed_below_rad"]
        per = actions.reshape(len(actions), -1, PER_ARM)
        waypoints, decisions = {}, {}
        for i, a in enumerate(arms[: self.n_active] if self.n_active else arms):
            closed = self._jaw_closed.setdefault(a.name, bool(a.jaw_closed))
            wps, first_change = [], None
            for j in range(len(per)):
                T = np.eye(4)
                T[:3, :3] = Rotation.from_quat(per[j, i, 3:7]).as_matrix()
                T[:3, 3] = per[j, i, :3]
                jaw = None
                if thr[i] is not None and (per[j, i, 7] < thr[i]) != closed:
                    closed = not closed
                    jaw = "close" if closed else "open"
                    first_change = first_change or jaw
                wps.append(Waypoint(T_obj_tip=T, duration_s=dt, jaw=jaw, label="dp3"))
            self._jaw_closed[a.name] = closed
            action = {"close": "approach", "open": "release"}.get(first_change, "track")
            waypoints[a.name] = wps
            decisions[a.name] = ArmDecision(arm=a.name, action=action, mode_after="holding" if closed else "free",
                                            jaw_closed_observed=bool(a.jaw_closed))
        return ControlChunk(waypoints=waypoints, decisions=decisions)


def baseline_checkpoint_meta(cfg, read_meta, *, needs: str, train_on_dataset: str) -> tuple[Path, dict]:
    """(checkpoint file, meta) of a baseline's ``cfg.checkpoint`` read by ``read_meta``, refusing a missing one
    (``needs``: the message) or a dataset folder passed in its place (``train_on_dataset``: the fix, with
    ``{path}`` for the dataset)."""
    if cfg.checkpoint is None:
        raise InputError(needs)
    path = Path(cfg.checkpoint)
    if (path / "meta" / "info.json").is_file():
        raise InputError(f"{path}: this is a dataset, not a checkpoint; {train_on_dataset.format(path=path)}")
    return read_meta(path)


def check_task_and_arms(cfg, ckpt: Path, meta: dict, what: str) -> None:
    """Refuse a baseline checkpoint (``meta``: its training record) trained on another task than ``cfg.task`` or on
    a robot with another number of arms than ``cfg.robot``; ``what`` names the checkpoint kind in the fix
    (``a DP3 checkpoint``)."""
    from flowkit.robots.registry import get_robot
    from flowkit.sim.tasks.base import get_task

    want = get_task(cfg.task).description
    if want not in meta["tasks"]:
        raise InputError(f"{ckpt}: trained on tasks {meta['tasks']}, not {cfg.task!r} ({want!r}); pass {what} "
                         f"trained on {cfg.task}")
    n_arms = len(get_robot(cfg.robot, **dict(cfg.robot_options)).arm_names)
    if n_arms * PER_ARM != int(meta["state_dim"]):
        raise InputError(f"{ckpt}: trained with state size {meta['state_dim']} ({meta['n_arms']} arms, robot "
                         f"{meta['robot_type']!r}) but robot {cfg.robot!r} has {n_arms} arms (state size "
                         f"{n_arms * PER_ARM}); train on a dataset of a robot with {n_arms} arms")


def cached_checkpoint(cache: dict, cfg, load, needs: str):
    """``load(cfg.checkpoint)``, once per process per resolved path (``cache``); ``needs``: the message when
    ``cfg.checkpoint`` is missing."""
    if cfg.checkpoint is None:
        raise ConfigError(needs)
    key = str(Path(cfg.checkpoint).resolve())
    if key not in cache:
        cache[key] = load(cfg.checkpoint)
    return cache[key]


def check_dp3_checkpoint(cfg) -> None:
    """Refuse a DP3 checkpoint that cannot drive ``cfg`` (a :class:`DeployConfig`): missing, not a DP3 checkpoint,
    trained on another task, on a robot with another number of arms (state size), or on clouds of another N.
    Raises :class:`InputError` naming the checkpoint, the field and the fix."""
    from flowkit.train.dp3 import read_dp3_meta

    ckpt, meta = baseline_checkpoint_meta(
        cfg, read_dp3_meta, needs="--policy dp3 needs --checkpoint runs/NAME (a run folder of `flowkit train DS "
        "--config pipelines/train/dp3_cpu.yaml`)", train_on_dataset="train DP3 on it with `flowkit train {path} "
        "--config pipelines/train/dp3_cpu.yaml --out runs/dp3` and pass runs/dp3")
    check_task_and_arms(cfg, ckpt, meta, "a DP3 checkpoint")
    from flowkit.deploy.run import expected_sizes

    _, n = expected_sizes(cfg)
    if n is not None and int(n) != int(meta["num_points"]):
        raise InputError(f"{ckpt}: trained on clouds of N = {meta['num_points']} points, but deploy perceives "
                         f"{n}; deploy with the dataset's N (--set pointclouds.num_points=... online, "
                         "DeployConfig.num_points with --perception true) or retrain")


_CACHE: dict[str, object] = {}


def build_dp3_policy(cfg, seed: int) -> DP3Policy:
    """The ``dp3`` policy of a :class:`DeployConfig` (its checkpoint loaded once per process)."""
    from flowkit.sim.tasks.base import get_task
    from flowkit.train.dp3 import load_dp3_checkpoint

    ckpt = cached_checkpoint(_CACHE, cfg, load_dp3_checkpoint, "--policy dp3 needs --checkpoint runs/NAME")
    return DP3Policy(ckpt, seed=seed, n_active=get_task(cfg.task).n_active_arms)

