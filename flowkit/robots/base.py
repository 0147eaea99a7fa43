"""The embodiment interface: :class:`Robot` (one per platform) with one or two :class:`Arm`.

The contact-flow controller talks only to this interface, so nothing task-specific lives here. A robot
is a kinematic model first: constructing one needs no simulator, its :attr:`Robot.features` (arm names,
joint names, limits, DOF) are static, and ``move_to`` / ``servo`` work on the numpy state alone.
``Robot.connect(client_id)`` additionally loads generated URDFs into a pybullet client, after which every
state change is mirrored there (see :mod:`flowkit.robots.pybullet_binding`).

Frames (every 3D quantity names its frame):

* ``world``: the simulator's world frame, z up, metres.
* ``tip``: the tool-tip frame of an arm. Origin at the jaw pivot (hinge), **z along the closed jaws
  toward their tips**, **x along the jaw hinge axis**; the two jaw branches open symmetrically in the
  tip y-z plane, branch "a" toward +y. Both robots use this convention.
* ``rcm``: the remote centre of motion (dVRK) or trocar port (LapSurgie), the point the shaft always
  passes through.
* ``cam``: the endoscope camera, OpenCV axes (x right, y down, z forward along the view), origin at the
  midpoint between the two optical centres of the stereo endoscope.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from flowkit.errors import ConfigError, FlowkitError, UnreachableTargetError
from flowkit.robots.transforms import as_pose_matrix

if TYPE_CHECKING:
    from flowkit.robots.pybullet_binding import PybulletBody


# ---------------------------------------------------------------------------------------------------------
# Static features
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class JointFeature:
    """One joint as static information: ``kind`` 'revolute' (radians) or 'prismatic' (metres)."""

    name: str
    kind: Literal["revolute", "prismatic"]
    lower: float
    upper: float

    def __post_init__(self) -> None:
        if self.kind not in ("revolute", "prismatic"):
            raise ConfigError(f"joint {self.name}: kind must be 'revolute' or 'prismatic', got {self.kind!r}")
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ConfigError(f"joint {self.name}: limits must be finite with lower < upper, got "
                              f"[{self.lower}, {self.upper}]")

    @property
    def unit(self) -> str:
        """'rad' for revolute joints, 'm' for prismatic ones."""
        return "rad" if self.kind == "revolute" else "m"


@dataclass(frozen=True, kw_only=True)
class ArmFeatures:
    """Static description of one arm.

    ``joints``: every joint of the arm in the order of :attr:`Arm.joint_positions`; the **jaw is last**.
    ``jaw_length_m``: pivot-to-tip length of one jaw branch. ``jaw_closed_below_rad``: the jaw counts as
    closed when its angle is below this. ``pose_dof``: DOF of the tool-tip pose the arm can command (6).
    """

    name: str
    joints: tuple[JointFeature, ...]
    jaw_length_m: float
    jaw_closed_below_rad: float
    pose_dof: int = 6

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Joint names, jaw last."""
        return tuple(j.name for j in self.joints)

    @property
    def dof(self) -> int:
        """Number of joints including the jaw."""
        return len(self.joints)

    @property
    def lower(self) -> np.ndarray:
        """(dof,) lower joint limits (rad or m, see each joint's unit)."""
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        """(dof,) upper joint limits (rad or m)."""
        return np.array([j.upper for j in self.joints])


@dataclass(frozen=True, kw_only=True)
class RobotFeatures:
    """Static description of a robot: readable without a simulator or a connection."""

    name: str
    arms: tuple[ArmFeatures, ...]
    control_dt_s: float
    has_camera: bool = True

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm names in a stable order (e.g. ('psm1', 'psm2'))."""
        return tuple(a.name for a in self.arms)

    def arm(self, name: str) -> ArmFeatures:
        """Features of arm ``name``; ConfigError lists the known arms."""
        for a in self.arms:
            if a.name == name:
                return a
        raise ConfigError(f"robot {self.name} has no arm {name!r}; arms: {list(self.arm_names)}")

    @property
    def state_names(self) -> tuple[str, ...]:
        """Flat joint-state names ``<arm>.<joint>`` over all arms (for dataset feature keys)."""
        return tuple(f"{a.name}.{j}" for a in self.arms for j in a.joint_names)


@dataclass(frozen=True, kw_only=True)
class IKResult:
    """Result of an inverse-kinematics solve.

    ``q``: (dof - 1,) joint positions without the jaw, in the arm's joint order. ``position_error_m`` and
    ``rotation_error_rad``: residual between the target and FK(q). ``success``: the residual is within the
    solver tolerance and q is within the joint limits. ``message``: why it failed, naming the joint.
    """

    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    success: bool
    message: str = ""
    iterations: int = 0
    extra: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------
# Arm
# ---------------------------------------------------------------------------------------------------------


class Arm(ABC):
    """One arm holding a jawed instrument.

    Subclasses implement the kinematics (:meth:`forward_tip`, :meth:`solve_ik`, :meth:`shaft_axis_world`,
    :meth:`remote_center_world`) and the URDF joint mapping; this base class owns the joint state, the jaw,
    the jaw key points and the mirroring into pybullet.
    """

    def __init__(self, features: ArmFeatures, *, q_home: np.ndarray, jaw_home_rad: float,
                 jaw_open_rad: float, jaw_closed_rad: float):
        self._features = features
        self._q = np.array(q_home, dtype=float)
        if self._q.shape != (features.dof - 1,):
            raise ConfigError(f"arm {features.name}: home joints must have {features.dof - 1} values "
                              f"(joints {list(features.joint_names[:-1])}), got {self._q.shape}")
        self._q_home = self._q.copy()
        self._jaw_home = float(jaw_home_rad)
        self._jaw = float(jaw_home_rad)
        self._jaw_open = float(jaw_open_rad)
        self._jaw_closed = float(jaw_closed_rad)
        self._body: PybulletBody | None = None
        self._saturation: tuple[float, float] | None = None
        self.saturated_steps = 0
        self._check_limits(self._q, what="home joints")
        self._check_jaw(self._jaw)

    # --- static ----------------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        """Arm name (e.g. 'psm1')."""
        return self._features.name

    @property
    def features(self) -> ArmFeatures:
        """Static joint names, limits and jaw geometry."""
        return self._features

    # --- kinematics, per embodiment ---------------------------------------------------------------------
    @abstractmethod
    def forward_tip(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_tip for joints ``q`` (dof - 1,) (jaw excluded). Pure numpy."""

    @abstractmethod
    def solve_ik(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Joints (jaw excluded) reaching ``T_world_tip``; never changes the arm state.

        ``q_seed`` (dof - 1,) picks among multiple solutions (closest wins) and seeds numerical refinement;
        default: the current joints. Returns an :class:`IKResult` whose ``success`` is False when the target
        is unreachable; it does not raise.
        """

    def nearest_pose_within_limits(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray | None:
        """The tool-tip pose nearest ``T_world_tip`` that the joint limits allow, for a target the IK refuses (a
        real arm's controller saturates at a limit): default, FK of the IK's answer clipped to the limits.
        None when the IK gave no finite answer. Embodiments with a better notion override it."""
        res = self.solve_ik(T_world_tip, q_seed)
        q = np.clip(np.asarray(res.q, float), self._features.lower[:-1], self._features.upper[:-1])
        return self.forward_tip(q) if np.all(np.isfinite(q)) else None

    @abstractmethod
    def remote_center_world(self) -> np.ndarray:
        """(3,) world position of the remote centre of motion / trocar port the shaft passes through."""

    @abstractmethod
    def shaft_axis_world(self, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(point (3,), unit direction (3,)) of the instrument shaft line in the world frame, direction
        pointing toward the tip; for joints ``q`` (default: current)."""

    @abstractmethod
    def _urdf_joint_positions(self, q: np.ndarray, jaw_rad: float) -> dict[str, float]:
        """Values of every movable URDF joint (by URDF joint name) for arm joints ``q`` and jaw angle."""

    # --- state ------------------------------------------------------------------------------------------
    @property
    def joint_positions(self) -> np.ndarray:
        """(dof,) current joint positions, jaw last, in :attr:`ArmFeatures.joint_names` order (copy)."""
        return np.append(self._q, self._jaw)

    @property
    def jaw_angle_rad(self) -> float:
        """Current jaw opening angle between the two branches (rad)."""
        return self._jaw

    @property
    def jaw_closed(self) -> bool:
        """True when the jaw angle is below :attr:`ArmFeatures.jaw_closed_below_rad`."""
        return self._jaw < self._features.jaw_closed_below_rad

    def tip_pose(self) -> np.ndarray:
        """(4, 4) T_world_tip of the current joints."""
        return self.forward_tip(self._q)

    def jaw_tip_points_world(self) -> np.ndarray:
        """(3, 3) world points, rows: jaw branch "a" tip, branch "b" tip, jaw base (pivot).

        A negative jaw angle (branches pressed together) is drawn as closed (0 rad).
        """
        T = self.tip_pose()
        half = 0.5 * max(self._jaw, 0.0)
        L = self._features.jaw_length_m
        p, y, z = T[:3, 3], T[:3, 1], T[:3, 2]
        a = p + L * (math.cos(half) * z + math.sin(half) * y)
        b = p + L * (math.cos(half) * z - math.sin(half) * y)
        return np.stack([a, b, p])

    def jaw_midpoint_world(self) -> np.ndarray:
        """(3,) world point halfway between the jaw pivot and the midpoint of the two branch tips: the
        centre of the grasping region (p^jaw of the paper's contact evidence)."""
        a, b, p = self.jaw_tip_points_world()
        return 0.5 * (p + 0.5 * (a + b))

    # --- commands ---------------------------------------------------------------------------------------
    def set_joint_positions(self, q: np.ndarray) -> None:
        """Set joints directly: (dof - 1,) without the jaw, or (dof,) with the jaw last. Checks limits."""
        q = np.asarray(q, dtype=float)
        n = self._features.dof - 1
        if q.shape == (n + 1,):
            self._check_jaw(float(q[-1]))
            self._jaw = float(q[-1])
            q = q[:-1]
        elif q.shape != (n,):
            raise ValueError(f"arm {self.name}: joint vector must have {n} or {n + 1} values "
                             f"({list(self._features.joint_names)}), got shape {q.shape}")
        self._check_limits(q, what="joints")
        self._q = q.copy()
        self._sync()

    def move_to(self, T_world_tip: np.ndarray, jaw: float | None = None) -> None:
        """Jump to ``T_world_tip`` through the IK at once (no lag, no noise); optionally set the jaw (rad).

        Raises :class:`UnreachableTargetError` (state unchanged) when the IK fails.
        """
        T = as_pose_matrix(T_world_tip, what=f"{self.name}.move_to(T_world_tip)")
        res = self._solve_or_raise(T)
        if jaw is not None:
            self._check_jaw(float(jaw))
            self._jaw = float(jaw)
        self._on_move_to(T)
        self._q = res.q.copy()
        self._sync()

    def servo(self, T_world_tip: np.ndarray) -> None:
        """One control step (``control_dt_s``) toward ``T_world_tip``. Embodiments add rate limits, lag or
        noise here. Raises :class:`UnreachableTargetError` (state unchanged) when the IK fails, unless
        :meth:`saturate_at_limits` is on and the target is within its tolerance of the limits: then the arm
        goes to :meth:`nearest_pose_within_limits` instead and ``saturated_steps`` counts it."""
        T = as_pose_matrix(T_world_tip, what=f"{self.name}.servo(T_world_tip)")
        try:
            self._q = self._servo_step(T)
        except UnreachableTargetError:
            q = None if self._saturation is None else self._saturated_step(T)
            if q is None:
                raise
            self._q = q
            self.saturated_steps += 1
        self._sync()

    def saturate_at_limits(self, max_position_m: float | None, max_rotation_rad: float = 0.0) -> None:
        """Servo like a joint-space controller that clamps at the joint limits: a target whose nearest pose
        within the limits is at most ``max_position_m`` / ``max_rotation_rad`` away is executed as that pose.
        ``None`` turns it off (the default: the scripted expert's targets must all be reachable)."""
        self._saturation = None if max_position_m is None else (float(max_position_m), float(max_rotation_rad))

    def _saturated_step(self, T_world_tip: np.ndarray) -> np.ndarray | None:
        """Joints of a servo step to :meth:`nearest_pose_within_limits` of a target the IK refused, when that pose
        is within the saturation tolerance and reachable; None otherwise (the caller re-raises the refusal)."""
        from flowkit.robots.transforms import pose_error

        max_m, max_rad = self._saturation
        T_sat = self.nearest_pose_within_limits(T_world_tip, self._q)
        if T_sat is None:
            return None
        pe, re = pose_error(T_world_tip, T_sat)
        if pe > max_m or re > max_rad:
            return None
        try:
            return self._servo_step(T_sat)
        except UnreachableTargetError:
            return None

    def set_jaw(self, angle_rad: float) -> None:
        """Set the jaw opening angle (rad) immediately; limits are checked."""
        self._check_jaw(float(angle_rad))
        self._jaw = float(angle_rad)
        self._sync()

    def open(self) -> None:
        """Open the jaw to the configured open angle."""
        self.set_jaw(self._jaw_open)

    def close(self) -> None:
        """Close the jaw to the configured closed angle (may be negative to squeeze)."""
        self.set_jaw(self._jaw_closed)

    def home(self) -> None:
        """Return to the configured home joints and jaw angle."""
        self._q = self._q_home.copy()
        self._jaw = self._jaw_home
        self._on_move_to(self.tip_pose())
        self._sync()

    # --- hooks ------------------------------------------------------------------------------------------
    def _servo_step(self, T_world_tip: np.ndarray) -> np.ndarray:
        """Joints after one servo step; default: exact IK (ideal controller)."""
        return self._solve_or_raise(T_world_tip).q

    def _on_move_to(self, T_world_tip: np.ndarray) -> None:
        """Called on move_to/home with the new target, e.g. to reset controller filter state."""

    def _solve_or_raise(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        res = self.solve_ik(T_world_tip, q_seed)
        if not res.success:
            p = np.round(T_world_tip[:3, 3], 4).tolist()
            raise UnreachableTargetError(
                f"{self.name}: tool-tip target at {p} m (world) is unreachable: {res.message}. "
                "Move the target into the workspace or change the base/port pose in the robot config."
            )
        return res

    # --- limits -----------------------------------------------------------------------------------------
    def _check_limits(self, q: np.ndarray, *, what: str, tol: float = 1e-9) -> None:
        for j, v in zip(self._features.joints[:-1], q):
            if not (j.lower - tol <= v <= j.upper + tol):
                raise ValueError(f"arm {self.name}: {what}: {j.name} = {v:.6g} {j.unit} is outside its "
                                 f"limits [{j.lower:.6g}, {j.upper:.6g}]")

    def _check_jaw(self, v: float) -> None:
        j = self._features.joints[-1]
        if not (j.lower <= v <= j.upper):
            raise ValueError(f"arm {self.name}: jaw angle {v:.6g} rad is outside [{j.lower:.6g}, {j.upper:.6g}]")

    def limit_violation(self, q: np.ndarray, tol: float = 1e-9) -> str:
        """'' when ``q`` (dof - 1,) is within the joint limits, else a message naming the first bad joint."""
        for j, v in zip(self._features.joints[:-1], q):
            if not (j.lower - tol <= v <= j.upper + tol):
                return f"{j.name} would be {v:.4g} {j.unit}, outside [{j.lower:.4g}, {j.upper:.4g}]"
        return ""

    # --- simulator mirroring ----------------------------------------------------------------------------
    @property
    def body(self) -> PybulletBody | None:
        """The pybullet body mirroring this arm, or None when not connected."""
        return self._body

    @property
    def body_id(self) -> int | None:
        """pybullet body unique id of this arm, or None when not connected."""
        return None if self._body is None else self._body.body_id

    @property
    def jaw_link_indices(self) -> tuple[int, int] | None:
        """pybullet link indices of jaw branches (a, b), or None when not connected (for contact queries)."""
        if self._body is None:
            return None
        return (self._body.link_index("jaw_a"), self._body.link_index("jaw_b"))

    def _attach(self, body: PybulletBody | None) -> None:
        self._body = body
        self._sync()

    def _sync(self) -> None:
        if self._body is not None:
            self._body.apply_joint_positions(self._urdf_joint_positions(self._q, self._jaw))


# ---------------------------------------------------------------------------------------------------------
# Robot
# ---------------------------------------------------------------------------------------------------------


class Robot(ABC):
    """A surgical platform: one or two arms and an endoscope camera.

    Subclasses set the class attributes ``name`` (registry key) and ``config_class`` (a frozen config
    dataclass) and build their arms in ``__init__``. Use :func:`flowkit.robots.get_robot` to build one.
    """

    name: ClassVar[str]
    config_class: ClassVar[type]

    def __init__(self, config):
        if not isinstance(config, self.config_class):
            raise ConfigError(f"robot {self.name}: config must be a {self.config_class.__name__}, "
                              f"got {type(config).__name__}")
        self.config = config
        self._arms: dict[str, Arm] = {}
        self._client_id: int | None = None
        self._static_bodies: list[int] = []

    # --- static ----------------------------------------------------------------------------------------
    @property
    def features(self) -> RobotFeatures:
        """Static features (arm names, joints, limits, DOF); no simulator needed."""
        return RobotFeatures(name=self.name, arms=tuple(a.features for a in self._arms.values()),
                             control_dt_s=self.control_dt_s)

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm names in a stable order."""
        return tuple(self._arms)

    @property
    def arms(self) -> dict[str, Arm]:
        """Arms by name (a copy of the mapping)."""
        return dict(self._arms)

    def arm(self, name: str) -> Arm:
        """Arm ``name``; ConfigError lists the known arms."""
        try:
            return self._arms[name]
        except KeyError:
            raise ConfigError(f"robot {self.name} has no arm {name!r}; arms: {list(self._arms)}") from None

    @property
    @abstractmethod
    def control_dt_s(self) -> float:
        """Duration of one :meth:`Arm.servo` step (s)."""

    @abstractmethod
    def camera_pose(self) -> np.ndarray:
        """(4, 4) T_world_cam of the stereo endoscope (OpenCV axes, origin between the two optical centres)."""

    def home(self) -> None:
        """Send every arm to its home joints."""
        for a in self._arms.values():
            a.home()

    # --- simulator ---------------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        """True after :meth:`connect` until :meth:`disconnect`."""
        return self._client_id is not None

    @property
    def client_id(self) -> int | None:
        """The pybullet physics client id, or None."""
        return self._client_id

    def connect(self, client_id: int) -> None:
        """Load this robot's generated URDFs into pybullet client ``client_id`` (fixed bases) and mirror the
        current joint state there from now on. Imports pybullet lazily."""
        if self._client_id is not None:
            raise FlowkitError(f"robot {self.name} is already connected to client {self._client_id}; "
                               "call disconnect() first")
        self._client_id = int(client_id)
        self._connect_bodies(self._client_id)

    def disconnect(self) -> None:
        """Remove this robot's bodies from the pybullet client (no-op when not connected)."""
        if self._client_id is None:
            return
        import pybullet as p

        for a in self._arms.values():
            if a.body is not None:
                a.body.remove()
                a._attach(None)
        for b in self._static_bodies:
            p.removeBody(b, physicsClientId=self._client_id)
        self._static_bodies = []
        self._client_id = None

    @abstractmethod
    def _connect_bodies(self, client_id: int) -> None:
        """Load the bodies and call ``arm._attach(body)`` for each arm."""
