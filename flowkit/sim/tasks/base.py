"""The task interface, the task registry and helpers shared by the scripted experts.

A task builds its scene into a :class:`~flowkit.sim.world.SimWorld` from a seeded generator, scripts an
expert as a generator of :class:`Segment` (tool-tip targets and jaw commands), and decides success from
simulator state only (body poses, grasp constraints, the segmentation buffer).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from flowkit.errors import ConfigError

if TYPE_CHECKING:
    from flowkit.sim.camera import StereoRig
    from flowkit.sim.grasp import Grasper
    from flowkit.sim.world import SceneObject, SimWorld

#: How the scripted expert behaves: a real attempt, or a deliberate failure for tests and negatives.
ExpertMode = Literal["success", "no_close", "wrong_region"]
EXPERT_MODES: tuple[str, ...] = ("success", "no_close", "wrong_region")


@dataclass(frozen=True, kw_only=True)
class Segment:
    """One piece of the expert script.

    ``targets``: arm name -> (4, 4) T_world_tip reached at the end of the segment (linear position,
    slerped rotation from where the arm is at the segment start); arms not named stay put.
    ``jaw``: arm name -> 'open' | 'close', applied at the segment start. ``duration_s``: simulated time.
    ``label``: phase name written to ``gt/phases.json``.
    """

    duration_s: float
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    jaw: dict[str, str] = field(default_factory=dict)
    label: str = ""


@dataclass
class TaskScene:
    """What a task built: the manipulated object and task-specific handles (``extra``)."""

    object: SceneObject
    """The manipulated object: its points are ``gt/tracks_world_m`` and its pixels the prompt/object mask."""
    center_world_m: np.ndarray
    """(3,) point the endoscope looks at."""
    extra: dict = field(default_factory=dict)


@dataclass
class EpisodeContext:
    """Live state handed to the expert generator and the success check."""

    world: SimWorld
    scene: TaskScene
    rig: StereoRig
    arms: dict  # arm name -> flowkit.robots.Arm, in robot order
    graspers: dict[str, Grasper]
    rng: np.random.Generator
    mode: str
    active_arms: tuple[str, ...]
    render_seg_left: object = None
    """Callable () -> (H, W) int32 left segmentation of the current state (for visibility checks)."""
    fps: float = 15.0
    """Recording frame rate (frames per second), for hold-duration checks."""
    object_history_world_m: list[np.ndarray] = field(default_factory=list)
    """Per recorded frame, (M, 3) tracked object points (appended by the episode runner)."""
    rgb_left_frames: list[np.ndarray] = field(default_factory=list)
    """Per recorded frame, (H, W, 3) uint8 left image (empty when frames are not rendered); a closed-loop
    driver reads the live endoscope from here."""
    rgb_right_frames: list[np.ndarray] = field(default_factory=list)
    """Per recorded frame, (H, W, 3) uint8 right image."""
    object_visible_history: list[np.ndarray] = field(default_factory=list)
    """Per recorded frame, (M,) bool: which tracked object points the left camera sees (``gt/track_visible``;
    empty when frames are not rendered)."""
    jaw_points_history: list[np.ndarray] = field(default_factory=list)
    """Per recorded frame, (n_arms, 3, 3) every arm's jaw points (branch tips, pivot), world frame, robot order:
    the robot's own kinematics (``gt/jaw_points_world_m``), for a closed-loop driver's proprioception."""
    jaw_closed_history: list = field(default_factory=list)
    """Per recorded frame, (n_arms,) whether each arm's jaw is closed (``gt/jaw_closed``), robot order."""
    task: Task | None = None
    """The task being run (its success check, for a closed-loop driver that stops on success)."""


@dataclass(frozen=True, kw_only=True)
class Outcome:
    """Result of a task's success check."""

    success: bool
    reason: str


class Task(ABC):
    """A registered surgical task. Subclasses set ``name``, ``description``, ``deformable``, ``n_active_arms``."""

    name: ClassVar[str]
    description: ClassVar[str]
    """Natural-language task string written to ``meta.json``."""
    deformable: ClassVar[bool]
    """Needs ``RESET_USE_DEFORMABLE_WORLD``."""
    n_active_arms: ClassVar[int]
    """Arms the expert uses (the first ones of the robot's ``arm_names``)."""

    @abstractmethod
    def build(
        self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left
    ) -> TaskScene:
        """Create the scene bodies around ``center_world_m`` (the robot's workspace centre).

        ``render_seg_left()`` -> (H, W) int32 renders the left segmentation of the scene as built so far
        (the robot is not loaded yet), for reference masks of targets before anything covers them.
        """

    @abstractmethod
    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Scripted, randomized expert; may read ``ctx`` between segments (the generator is lazy)."""

    @abstractmethod
    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Success from simulator state at the end of the episode."""


_TASKS: dict[str, type[Task]] = {}


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator registering ``cls`` under ``cls.name``; a name registered twice raises."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{cls.__qualname__}: set a class attribute `name` before registering")
    if name in _TASKS:
        raise ConfigError(f"task {name!r} is already registered by {_TASKS[name].__qualname__}")
    _TASKS[name] = cls
    return cls


def get_task(name: str) -> Task:
    """A new instance of task ``name``; ConfigError lists the registered tasks."""
    import flowkit.sim.tasks  # noqa: F401  (registers the built-in tasks)

    try:
        return _TASKS[name]()
    except KeyError:
        raise ConfigError(f"unknown task {name!r}; known tasks: {sorted(_TASKS)}") from None


def available_tasks() -> list[str]:
    """Sorted names of the registered tasks."""
    import flowkit.sim.tasks  # noqa: F401

    return sorted(_TASKS)


# --- pose helpers for the experts -------------------------------------------------------------------------


def grasp_pose(
    arm, point_world_m: np.ndarray, hinge_dir_world: np.ndarray, *, tilt_toward_rcm: float = 0.35,
    standoff_m: float = 0.0,
) -> np.ndarray:
    """(4, 4) T_world_tip that puts the jaw midpoint on ``point_world_m`` with the hinge along ``hinge_dir_world``.

    The jaws approach mostly from above (tip z down), tilted toward the arm's remote centre by
    ``tilt_toward_rcm`` (0: straight down, 1: along the shaft) so the wrist stays in range.
    ``standoff_m`` backs the tip off along its approach axis (a pre-grasp pose).
    """
    down = np.array([0.0, 0.0, -1.0])
    shaft = np.asarray(point_world_m, float) - arm.remote_center_world()
    shaft /= np.linalg.norm(shaft)
    z = (1.0 - tilt_toward_rcm) * down + tilt_toward_rcm * shaft
    z /= np.linalg.norm(z)
    x = np.asarray(hinge_dir_world, float)
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    half_len = 0.5 * arm.features.jaw_length_m
    T[:3, 3] = np.asarray(point_world_m, float) - (half_len + standoff_m) * z
    return T


def interp_pose(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """(4, 4) pose a fraction ``a`` in [0, 1] from ``T0`` to ``T1``: linear position, slerped rotation."""
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    T = np.eye(4)
    T[:3, :3] = Slerp([0.0, 1.0], rots)(a).as_matrix()
    T[:3, 3] = (1 - a) * T0[:3, 3] + a * T1[:3, 3]
    return T


def path_reachable(arm, waypoints: list[np.ndarray], *, samples: int = 8) -> bool:
    """True when the arm's IK reaches the whole path from its current tip pose through ``waypoints``.

    Each leg is sampled at ``samples`` poses the way the episode interpolates segments, and each solve is
    seeded with the previous solution, as consecutive servo steps are. Pure: the arm does not move.
    """
    q = arm.joint_positions[:-1]
    T_prev = arm.tip_pose()
    for T in waypoints:
        for a in np.linspace(1.0 / samples, 1.0, samples):
            res = arm.solve_ik(interp_pose(T_prev, T, float(a)), q)
            if not res.success:
                return False
            q = res.q
        T_prev = T
    return True


def reachable_hinge(arm, hinge_dir_world: np.ndarray, plan) -> np.ndarray:
    """The jaw hinge direction, ``hinge_dir_world`` or its opposite, whose plan the arm can follow.

    The jaws are symmetric, so flipping the hinge is the same grasp turned 180 degrees about the approach
    axis; it often keeps a wrist joint inside its limits. ``plan(hinge) -> list of (4, 4) waypoints``.
    Returns ``hinge_dir_world`` when both or neither are reachable (the episode then reports the failure).
    """
    h = np.asarray(hinge_dir_world, float)
    if path_reachable(arm, plan(h)) or not path_reachable(arm, plan(-h)):
        return h
    return -h


def first_reachable(arm, hinge_dir_world: np.ndarray, plans) -> tuple[np.ndarray, int]:
    """(hinge, k): the first of ``plans`` (callables hinge -> waypoints, most ambitious first) that the arm
    can follow with ``hinge_dir_world`` or its opposite (:func:`reachable_hinge`); (hinge, 0) when none."""
    h = np.asarray(hinge_dir_world, float)
    for k, plan in enumerate(plans):
        for cand in (h, -h):
            if path_reachable(arm, plan(cand)):
                return cand, k
    return h, 0


def translated(T: np.ndarray, delta_world_m) -> np.ndarray:
    """Copy of pose ``T`` moved by ``delta_world_m`` (3,) in the world frame."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] += np.asarray(delta_world_m, float)
    return out


def visible_fraction(seg: np.ndarray, reference_mask: np.ndarray, cover_ids: list[int]) -> float:
    """Fraction of ``reference_mask`` pixels not covered by any body in ``cover_ids`` (tools may pass in front)."""
    n = int(reference_mask.sum())
    if n == 0:
        return 0.0
    covered = np.isin(seg, cover_ids) & reference_mask
    return 1.0 - float(covered.sum()) / n
