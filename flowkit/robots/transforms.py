"""Rigid transforms in pure numpy: ``T_a_b`` is a (4, 4) homogeneous matrix mapping points in frame b to frame a.

The :class:`Pose` dataclass is the hashable, validated way configs spell a frame; everything numerical
works on (4, 4) float64 arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from flowkit.errors import ConfigError


def rot_x(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about x by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=float)


def rot_y(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about y by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]], dtype=float)


def rot_z(angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about z by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)


def rot_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(4, 4) rotation about the unit vector ``axis`` (3,) by ``angle_rad`` (Rodrigues)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(axis, float) * angle_rad).as_matrix()
    return T


def trans(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """(4, 4) pure translation by (x, y, z) metres."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def make_T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, without a general matrix inverse."""
    R, p = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ p
    return Ti


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of the rotation taking R_a to R_b; both (3, 3)."""
    R = R_a.T @ R_b
    # atan2 of (sin, cos) keeps full precision near 0 and pi, unlike acos of the trace
    s = 0.5 * math.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2)
    c = 0.5 * (np.trace(R) - 1.0)
    return float(math.atan2(s, c))


def pose_error(T_target: np.ndarray, T_actual: np.ndarray) -> tuple[float, float]:
    """(position error in metres, rotation error in radians) between two (4, 4) poses."""
    return (
        float(np.linalg.norm(T_target[:3, 3] - T_actual[:3, 3])),
        rotation_angle_rad(T_target[:3, :3], T_actual[:3, :3]),
    )


def log_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) (axis * angle, rad) of a (3, 3) rotation matrix."""
    return Rotation.from_matrix(R).as_rotvec()


def as_pose_matrix(T: np.ndarray, *, what: str = "pose") -> np.ndarray:
    """Check that ``T`` is a finite rigid (4, 4) transform and return it as float64.

    Raises ``ValueError`` naming ``what`` when it is not (wrong shape, NaN, non-orthonormal rotation).
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{what} must be a (4, 4) homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what} contains NaN or inf: {T.tolist()}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{what} rotation block is not a proper rotation (R^T R != I or det < 0)")
    if np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-12:
        raise ValueError(f"{what} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


@dataclass(frozen=True, kw_only=True)
class Pose:
    """A frame in a parent frame, as a hashable config value.

    ``position_m``: (x, y, z) metres in the parent frame. ``quat_xyzw``: unit quaternion (x, y, z, w)
    of the frame's orientation in the parent frame (scipy/pybullet order).
    """

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if len(self.position_m) != 3 or not all(math.isfinite(float(v)) for v in self.position_m):
            raise ConfigError(f"Pose.position_m must be 3 finite numbers (metres), got {self.position_m!r}")
        if len(self.quat_xyzw) != 4 or not all(math.isfinite(float(v)) for v in self.quat_xyzw):
            raise ConfigError(f"Pose.quat_xyzw must be 4 finite numbers (x, y, z, w), got {self.quat_xyzw!r}")
        n = math.sqrt(sum(float(v) ** 2 for v in self.quat_xyzw))
        if abs(n - 1.0) > 1e-6:
            raise ConfigError(
                f"Pose.quat_xyzw must be a unit quaternion, got norm {n:.6f} ({self.quat_xyzw!r}); "
                "normalise it or build the pose with Pose.from_matrix()"
            )
        object.__setattr__(self, "position_m", tuple(float(v) for v in self.position_m))
        object.__setattr__(self, "quat_xyzw", tuple(float(v) for v in self.quat_xyzw))

    def matrix(self) -> np.ndarray:
        """(4, 4) T_parent_frame."""
        return make_T(Rotation.from_quat(self.quat_xyzw).as_matrix(), np.array(self.position_m))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        """Pose of a (4, 4) rigid transform T_parent_frame."""
        T = as_pose_matrix(T, what="Pose.from_matrix(T)")
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        return cls(position_m=tuple(T[:3, 3]), quat_xyzw=tuple(q / np.linalg.norm(q)))

    @classmethod
    def look_at(
        cls,
        eye_m: tuple[float, float, float],
        target_m: tuple[float, float, float],
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Pose:
        """Frame at ``eye_m`` whose **-z** axis points at ``target_m`` and whose +y is as close to ``up`` as
        possible (all in the parent frame).

        This is the convention of remote-centre frames (T_world_rcm): the instrument shaft at zero joints
        points along -z. Raises :class:`ConfigError` if eye == target or the view is parallel to ``up``.
        """
        eye, target, up_v = (np.asarray(v, float) for v in (eye_m, target_m, up))
        d = target - eye
        if np.linalg.norm(d) < 1e-9:
            raise ConfigError(f"Pose.look_at: eye {eye_m} and target {target_m} coincide")
        z = -d / np.linalg.norm(d)
        y = up_v - (up_v @ z) * z
        if np.linalg.norm(y) < 1e-9:
            raise ConfigError(f"Pose.look_at: view direction {tuple(d)} is parallel to up {up}; pick another up")
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        return cls.from_matrix(make_T(np.column_stack([x, y, z]), eye))

    @classmethod
    def camera_look_at(
        cls,
        eye_m: tuple[float, float, float],
        target_m: tuple[float, float, float],
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Pose:
        """Camera frame (OpenCV: z toward ``target_m``, y down, x right) at ``eye_m``, image upright w.r.t.
        ``up``."""
        T = cls.look_at(eye_m, target_m, up).matrix()
        T[:3, 1:3] *= -1.0  # (x, y, -z)-toward-target frame -> (x, -y down, z toward target)
        return cls.from_matrix(T)
