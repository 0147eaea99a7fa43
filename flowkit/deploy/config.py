"""``flowkit deploy`` options: one frozen config for a batch of closed-loop rollouts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from flowkit.control.config import ControllerConfig
from flowkit.errors import ConfigError

#: Default rollout length per task, simulated seconds (about twice the scripted expert's episode).
DEFAULT_MAX_DURATION_S: dict[str, float] = {
    "needle_pickup": 12.0, "single_reveal": 14.0, "bimanual_reveal": 16.0, "needle_handover": 18.0,
}
#: First evaluation seed: disjoint from the recording seeds (``flowkit sim record`` starts at 0 and benchmarks
#: record at most a few thousand per task).
EVAL_SEED = 900_000
PERCEPTION_MODES = ("online", "true")


@dataclass(frozen=True, kw_only=True)
class DeployConfig:
    """A batch of seeded rollouts of one policy on one task and robot, in simulation."""

    task: str
    robot: str = "dvrk"
    policy: str = "model"
    """Registered policy (``flowkit.deploy.policy.available_policies()``): ``model`` or ``oracle``."""
    checkpoint: Path | None = None
    """Run or step folder of ``flowkit train`` (``--policy model``)."""
    episodes: int = 10
    seed: int = EVAL_SEED
    """First seed; rollouts use ``seed, seed + 1, ...`` (disjoint from training seeds by default)."""
    viewpoint: str = "default"
    robot_options: tuple[tuple[str, float], ...] = ()
    out: Path = Path("deploy-out")
    save: Path | None = None
    """Write a rerun recording of the rollouts here (.rrd)."""
    workers: int = 1
    resolution: tuple[int, int] = (320, 240)
    """(width, height) of each eye, pixels, for online perception."""
    perception: str = "online"
    """``online``: the extraction's stages frame by frame on the rendered stereo video; ``true``: the simulator's
    points (the top rung of the oracle ladder, no rendering)."""
    pipeline: str = "default"
    pipeline_overrides: tuple[str, ...] = ()
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    horizon: int = 16
    """H of the oracle's answers (a model policy uses its checkpoint's H)."""
    num_queries: int = 64
    """K queries (true perception; online perception takes the pipeline's)."""
    num_points: int = 1024
    """N cloud points (true perception; online perception takes the pipeline's)."""
    model_samples: int = 1
    """Generator samples per replanning, averaged (``--policy model``; 1: a single sample)."""
    model_noise_scale: float = 1.0
    """Sampling temperature of the generator's starting noise (``--policy model``; 1: a sample of the learned
    distribution, the paper's; 0: one deterministic prediction from the prior's mean)."""
    max_duration_s: float | None = None
    """Rollout time limit, simulated seconds (None: DEFAULT_MAX_DURATION_S of the task)."""
    progress: bool = True

    def __post_init__(self) -> None:
        from flowkit.sim.camera import VIEWPOINTS
        from flowkit.sim.tasks.base import available_tasks

        if self.task not in available_tasks():
            raise ConfigError(f"DeployConfig.task = {self.task!r}; choose one of {available_tasks()}")
        if self.viewpoint not in VIEWPOINTS:
            raise ConfigError(f"DeployConfig.viewpoint = {self.viewpoint!r}; choose one of {sorted(VIEWPOINTS)}")
        if self.perception not in PERCEPTION_MODES:
            raise ConfigError(f"DeployConfig.perception = {self.perception!r}; choose one of {PERCEPTION_MODES}")
        if self.episodes < 1:
            raise ConfigError(f"DeployConfig.episodes = {self.episodes!r}; give >= 1")
        if self.seed < 0:
            raise ConfigError(f"DeployConfig.seed = {self.seed!r}; seeds are non-negative")
        if not 1 <= self.model_samples <= 64:
            raise ConfigError(f"DeployConfig.model_samples = {self.model_samples!r}; give 1 to 64")
        if not (isinstance(self.model_noise_scale, (int, float)) and 0.0 <= self.model_noise_scale <= 2.0):
            raise ConfigError(f"DeployConfig.model_noise_scale = {self.model_noise_scale!r}; give 0 to 2 (1: sample, "
                              "0: deterministic)")
        if self.workers < 1:
            raise ConfigError(f"DeployConfig.workers = {self.workers!r}; give >= 1")
        if self.num_queries < 1 or self.num_points < 1:
            raise ConfigError(f"DeployConfig.num_queries = {self.num_queries!r}, num_points = {self.num_points!r}; "
                              "give K >= 1 queries and N >= 1 cloud points")
        if self.horizon < self.controller.replan_steps:
            raise ConfigError(f"DeployConfig.horizon = {self.horizon} is shorter than controller.replan_steps = "
                              f"{self.controller.replan_steps}")
        if self.max_duration_s is not None and not 0.5 <= self.max_duration_s <= 600:
            raise ConfigError(f"DeployConfig.max_duration_s = {self.max_duration_s!r}; give seconds in [0.5, 600]")
        w, h = self.resolution
        if not (32 <= w <= 4096 and 32 <= h <= 4096):
            raise ConfigError(f"DeployConfig.resolution = {self.resolution!r}; give (width, height) in [32, 4096]")

    @property
    def duration_s(self) -> float:
        """The rollout time limit in simulated seconds."""
        return self.max_duration_s if self.max_duration_s is not None else DEFAULT_MAX_DURATION_S.get(self.task, 15.0)

    def episode_config(self, seed: int, *, render: bool):
        """The simulator's :class:`EpisodeConfig` of rollout ``seed`` (the scene drawn like ``flowkit sim record``'s)."""
        from flowkit.sim.camera import StereoCameraConfig
        from flowkit.sim.episode import EpisodeConfig

        w, h = self.resolution
        return EpisodeConfig(task=self.task, robot=self.robot, robot_options=self.robot_options, seed=seed,
                             camera=StereoCameraConfig(width=w, height=h), viewpoint=self.viewpoint,
                             render_frames=render, record_depth=False)
