"""``flowkit eval`` options: one frozen config for a suite of comparisons (the paper's experiments)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from flowkit.control.config import ControllerConfig
from flowkit.deploy.config import EVAL_SEED, PERCEPTION_MODES
from flowkit.errors import ConfigError
from flowkit.train.metrics import MAX_FLOW_TOP_K


@dataclass(frozen=True)
class Suite:
    """What a named suite runs by default, per robot: tasks, viewpoints and methods."""

    tasks: dict[str, tuple[str, ...]]
    viewpoints: dict[str, tuple[str, ...]]
    methods: tuple[str, ...]


#: Named suites. ``paper``: Tables I-II on the dVRK (four tasks), Table III on LapSurgie (the two reveal tasks,
#: similar and extreme views).
SUITES: dict[str, Suite] = {
    "paper": Suite(
        tasks={"dvrk": ("single_reveal", "bimanual_reveal", "needle_pickup", "needle_handover"),
               "lapsurgie": ("single_reveal", "bimanual_reveal")},
        viewpoints={"dvrk": ("default",), "lapsurgie": ("similar", "extreme")},
        methods=("oracle", "surgflow", "object_flow", "surgflow_no_aug", "random", "max_flow")),
}


@dataclass(frozen=True, kw_only=True)
class EvalSuiteConfig:
    """A suite of methods x tasks x viewpoints on one robot, written into ``out`` (``flowkit eval``)."""

    out: Path
    """Report folder (``reports/NAME``): report.md, figures, trials.jsonl, per-cell rollout logs (and recordings)."""
    suite: str = "paper"
    robot: str = "dvrk"
    tasks: tuple[str, ...] = ()
    """Tasks (empty: the suite's tasks for the robot)."""
    methods: tuple[str, ...] = ()
    """Registered method names (empty: the suite's methods)."""
    viewpoints: tuple[str, ...] = ()
    """Endoscope viewpoints of the task-success trials (empty: the suite's for the robot)."""
    checkpoints: tuple[tuple[str, Path], ...] = ()
    """(name, run folder) of each checkpoint the methods need (``--checkpoint NAME=PATH``)."""
    trials: int = 30
    """Closed-loop trials per method x task x viewpoint (seeds ``seed, seed + 1, ...``)."""
    decision_seeds: int = 10
    """Evaluation seeds per task whose demonstrations give the decision states of grasp-point accuracy."""
    decision_lead_frames: int = 16
    """A decision state is this many frames before the grasp onset (clamped to frame 1), for every method. Default
    16 = H (the paper's and the presets' horizon): the earliest state whose predicted horizon holds the grasp. At the
    onset itself the grasping jaw already sits on the grasp point, so a method that reads the tools (Tool Flow, whose
    queries are the jaw midpoints) is told the answer (0.1 mm from the truth on needle_pickup); 8 frames before it
    the scripted expert's jaw hovers right above the grasp point (0.1-0.2 mm off in the horizontal plane, 17-21 mm
    above), which still tells it; 16 frames before, it is 9-16 mm away sideways, still approaching."""
    seed: int = EVAL_SEED
    """First evaluation seed (refused when it overlaps a checkpoint's training seeds)."""
    perception: str = "online"
    resolution: tuple[int, int] = (320, 240)
    max_duration_s: float | None = None
    """Rollout time limit, simulated seconds (None: the deploy default per task)."""
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    model_samples: int = 1
    """Generator samples per replanning in rollouts (the paper's setting: 1)."""
    grasp_samples: int = 5
    """Generator samples averaged at a decision state (as ``flowkit train --eval-only``)."""
    top_k: int = MAX_FLOW_TOP_K
    """Max Flow's k."""
    workers: int = 1
    save_rollouts: int = 0
    """Record the first N trials of each success cell to ``OUT/rollouts/<method>-<task>-<viewpoint>.rrd`` (rerun).
    Default 0: a recording keeps every replanning step of a trial in memory and on disk, and a suite has up to
    24 cells; turn it on to look at a few trials. Trials that finished before it was turned on are not re-run to
    be recorded (the report says which cells have no recording)."""
    progress: bool = True

    def __post_init__(self) -> None:
        from flowkit.robots.registry import available_robots
        from flowkit.sim.camera import VIEWPOINTS
        from flowkit.sim.tasks.base import available_tasks

        if self.suite not in SUITES:
            raise ConfigError(f"EvalSuiteConfig.suite = {self.suite!r}; choose one of {sorted(SUITES)}")
        if self.robot not in available_robots():
            raise ConfigError(f"EvalSuiteConfig.robot = {self.robot!r}: unknown robot; choose one of "
                              f"{available_robots()}")
        for t in self.tasks:
            if t not in available_tasks():
                raise ConfigError(f"EvalSuiteConfig.tasks: {t!r} is not a task; choose from {available_tasks()}")
        for v in self.viewpoints:
            if v not in VIEWPOINTS:
                raise ConfigError(f"EvalSuiteConfig.viewpoints: {v!r}; choose from {sorted(VIEWPOINTS)}")
        from flowkit.eval.methods import get_method

        for m in self.methods:
            get_method(m)
        if self.perception not in PERCEPTION_MODES:
            raise ConfigError(f"EvalSuiteConfig.perception = {self.perception!r}; choose one of {PERCEPTION_MODES}")
        for name in ("trials", "grasp_samples", "top_k", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"EvalSuiteConfig.{name} = {getattr(self, name)!r}; give >= 1")
        if self.save_rollouts < 0:
            raise ConfigError(f"EvalSuiteConfig.save_rollouts = {self.save_rollouts!r}; give >= 0 (0: no recordings)")
        if not (isinstance(self.decision_lead_frames, int) and self.decision_lead_frames >= 0):
            raise ConfigError(f"EvalSuiteConfig.decision_lead_frames = {self.decision_lead_frames!r}; give an integer "
                              ">= 0 (0: the grasp onset itself)")
        if self.decision_seeds < 0:
            raise ConfigError(f"EvalSuiteConfig.decision_seeds = {self.decision_seeds!r}; give >= 0 (0: no Table II)")
        if self.seed < 0:
            raise ConfigError(f"EvalSuiteConfig.seed = {self.seed!r}; seeds are non-negative")
        names = [n for n, _ in self.checkpoints]
        if len(set(names)) != len(names):
            raise ConfigError(f"EvalSuiteConfig.checkpoints: a name is given twice in {names}")

    @property
    def task_list(self) -> tuple[str, ...]:
        """The tasks evaluated."""
        return self.tasks or SUITES[self.suite].tasks.get(self.robot, SUITES[self.suite].tasks["dvrk"])

    @property
    def method_list(self) -> tuple[str, ...]:
        """The methods asked for."""
        return self.methods or SUITES[self.suite].methods

    @property
    def viewpoint_list(self) -> tuple[str, ...]:
        """The viewpoints of the task-success trials."""
        return self.viewpoints or SUITES[self.suite].viewpoints.get(self.robot, ("default",))

    @property
    def checkpoint_map(self) -> dict[str, Path]:
        """name -> checkpoint path."""
        return {n: Path(p) for n, p in self.checkpoints}

    @property
    def trial_seeds(self) -> list[int]:
        """Seeds of the closed-loop trials."""
        return [self.seed + i for i in range(self.trials)]

    @property
    def grasp_seeds(self) -> list[int]:
        """Seeds whose demonstrations give the decision states (the first trial seeds, then on)."""
        return [self.seed + i for i in range(self.decision_seeds)]


def read_methods_file(path: str | Path) -> dict[str, Path]:
    """Checkpoints of a methods YAML/JSON file: ``{checkpoints: {NAME: PATH}}`` or a flat ``{NAME: PATH}``;
    relative paths are taken from the file's folder. Raises :class:`ConfigError` naming the file and the field."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: cannot read the methods file ({exc})") from None
    if isinstance(data, dict) and "checkpoints" in data:
        data = data["checkpoints"]
    if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
        raise ConfigError(f"{p}: checkpoints: give a mapping NAME: PATH, e.g. `checkpoints: {{surgflow: runs/sf}}`")
    return {str(k): (Path(v) if Path(v).is_absolute() else p.parent / v) for k, v in data.items()}
