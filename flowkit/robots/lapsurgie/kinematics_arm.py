"""The humanoid arm + instrument as a kinematic tree (torso frame) and its damped-least-squares IK.

Arm (right-arm joint coordinates; the left arm mirrors through the torso x-z plane by negating the axes
of the roll/yaw joints, so mirror-symmetric postures have equal joint values): shoulder pitch (y), roll
(x), yaw (z) at the shoulder; elbow (-y, positive = flexion) after the upper arm; a spherical wrist (roll
about the forearm, pitch y, yaw x) after the forearm; the hand frame ``flange`` points along the forearm
and the instrument ``grip`` sits ``wrist_to_grip_m`` further, shaft along the hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowkit.robots.kinematic_tree import KinematicTree, Shape, TreeJoint, jaw_joints, segment_cylinder
from flowkit.robots.lapsurgie.configuration_lapsurgie import (
    ARM_JOINT_NAMES,
    ARM_LOWER_RIGHT,
    ARM_UPPER_RIGHT,
    MIRRORED,
    LapSurgieConfig,
)
from flowkit.robots.transforms import log_rotation, rot_x, rot_z, trans

SKIN_RGBA = (0.55, 0.57, 0.62, 1.0)
SHAFT_RGBA = (0.12, 0.12, 0.14, 1.0)
METAL_RGBA = (0.8, 0.8, 0.82, 1.0)

_AXES = ((0, 1, 0), (1, 0, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (1, 0, 0))


def arm_tree(cfg: LapSurgieConfig, side: str) -> KinematicTree:
    """Tree rooted at ``torso``: 7 arm joints, ``flange``, ``grip``, instrument pitch/yaw, ``tip``, jaws."""
    inst = cfg.instrument
    sy = 1.0 if side == "left" else -1.0
    sx, _, sz = cfg.shoulder_offset_m
    sh = (sx, sy * abs(cfg.shoulder_offset_m[1]), sz)
    origins = [trans(*sh), np.eye(4), np.eye(4), trans(z=-cfg.upper_arm_m), np.eye(4), trans(z=-cfg.forearm_m),
               np.eye(4)]
    links = ["shoulder_pitch_link", "shoulder_roll_link", "upper_arm", "forearm", "wrist_roll_link",
             "wrist_pitch_link", "hand"]
    shapes = {
        "upper_arm": (segment_cylinder((0, 0, 0), (0, 0, -cfg.upper_arm_m), 0.028, rgba=SKIN_RGBA, collide=False),
                      Shape(kind="sphere", size=(0.04,), rgba=SKIN_RGBA, collide=False)),
        "forearm": (segment_cylinder((0, 0, 0), (0, 0, -cfg.forearm_m), 0.024, rgba=SKIN_RGBA, collide=False),),
        "hand": (Shape(kind="box", size=(0.05, 0.03, 0.06), T_link_shape=trans(z=-0.035), rgba=SKIN_RGBA,
                       collide=False),),
    }
    joints = []
    parent = "torso"
    for name, origin, axis, mirrored, lo, hi, child in zip(ARM_JOINT_NAMES, origins, _AXES, MIRRORED,
                                                           ARM_LOWER_RIGHT, ARM_UPPER_RIGHT, links):
        ax = tuple(-a for a in axis) if (mirrored and side == "left") else axis
        joints.append(TreeJoint(name=name, kind="revolute", parent=parent, child=child, origin=origin, axis=ax,
                                lower=lo, upper=hi, shapes=shapes.get(child, ()), mass_kg=0.5))
        parent = child
    # hand frame: z along the forearm (away from the elbow)
    joints.append(TreeJoint(name="flange_fixed", kind="fixed", parent="hand", child="flange", origin=rot_x(math.pi)))
    g = inst.grip_to_shaft_m
    grip_shapes = (
        Shape(kind="box", size=(0.018, 0.03, 0.08), T_link_shape=trans(z=0.5 * g - 0.02), rgba=(0.2, 0.3, 0.6, 1.0),
              collide=False),
        segment_cylinder((0, 0, g), (0, 0, inst.grip_to_wrist_m - 0.003), 0.0025, rgba=SHAFT_RGBA),
    )
    joints.append(TreeJoint(name="grip_fixed", kind="fixed", parent="flange", child="grip",
                            origin=trans(z=cfg.wrist_to_grip_m), shapes=grip_shapes, mass_kg=0.1))
    joints.append(TreeJoint(name="instrument_pitch", kind="revolute", parent="grip", child="instrument_pitch_link",
                            origin=trans(z=inst.grip_to_wrist_m), axis=(1, 0, 0), lower=-inst.wrist_limit_rad,
                            upper=inst.wrist_limit_rad, mass_kg=0.005,
                            shapes=(segment_cylinder((0, 0, 0), (0, 0, inst.wrist_link_m), 0.0022,
                                                     rgba=METAL_RGBA),)))
    joints.append(TreeJoint(name="instrument_yaw", kind="revolute", parent="instrument_pitch_link", child="tip",
                            origin=trans(z=inst.wrist_link_m) @ rot_z(math.pi / 2), axis=(1, 0, 0),
                            lower=-inst.wrist_limit_rad, upper=inst.wrist_limit_rad, mass_kg=0.002))
    joints += jaw_joints("tip", inst.jaw_length_m, *inst.jaw_limits_rad, rgba=METAL_RGBA)
    return KinematicTree("torso", joints)


def torso_shapes(cfg: LapSurgieConfig) -> tuple[Shape, ...]:
    """Visual-only primitive humanoid body (pelvis, torso, head) in the torso frame."""
    sh = cfg.shoulder_offset_m
    return (
        Shape(kind="box", size=(0.12, 0.22, 0.12), T_link_shape=trans(z=0.0), rgba=SKIN_RGBA, collide=False),
        Shape(kind="box", size=(0.14, 2 * abs(sh[1]) - 0.06, sh[2] - 0.06), T_link_shape=trans(z=0.5 * sh[2] + 0.02),
              rgba=SKIN_RGBA, collide=False),
        Shape(kind="sphere", size=(0.07,), T_link_shape=trans(z=sh[2] + 0.14), rgba=SKIN_RGBA, collide=False),
    )


@dataclass(frozen=True)
class DLSResult:
    """Arm joints (7,), residual and whether it converged within the limits."""

    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    success: bool
    iterations: int


def dls_ik(tree: KinematicTree, link: str, T_base_target: np.ndarray, q0: np.ndarray, lower: np.ndarray,
           upper: np.ndarray, q_rest: np.ndarray, *, fixed: dict[str, float] | None = None, max_iter: int = 200,
           tol_m: float = 1e-9, tol_rad: float = 1e-9, damping: float = 0.01, rest_gain: float = 0.2,
           max_step_rad: float = 0.3) -> DLSResult:
    """Damped least squares on the first 7 movable joints to bring ``link`` to ``T_base_target`` (4, 4).

    ``dq = J^T (J J^T + damping^2 I)^-1 e`` plus a null-space pull toward ``q_rest`` while far from the
    target, each step clipped to ``max_step_rad`` and to the joint limits (so limits always hold).
    ``fixed``: values of the other joints (e.g. the instrument wrist), which do not affect ``link``.
    """
    names = ARM_JOINT_NAMES
    q = np.clip(np.asarray(q0, float), lower, upper)
    fixed = fixed or {}
    R_t, p_t = T_base_target[:3, :3], T_base_target[:3, 3]
    pe = re = math.inf
    for it in range(1, max_iter + 1):
        T, axes = tree.forward_with_axes({**fixed, **dict(zip(names, q))})
        Tc = T[link]
        e_p = p_t - Tc[:3, 3]
        e_r = log_rotation(R_t @ Tc[:3, :3].T)
        pe, re = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
        if pe < tol_m and re < tol_rad:
            return DLSResult(q, pe, re, True, it)
        J = np.empty((6, 7))
        for i, n in enumerate(names):
            o, a = axes[n]
            J[:3, i] = np.cross(a, Tc[:3, 3] - o)
            J[3:, i] = a
        e = np.concatenate([e_p, e_r])
        far = pe + 0.1 * re > 1e-3
        # damped far from the target (robust near singularities), plain Gauss-Newton for the last digits
        lam2 = damping**2 if far else 1e-12
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
        if far:  # exact null-space pull toward the rest posture (does not disturb the task to first order)
            N = np.eye(7) - np.linalg.pinv(J) @ J
            dq += N @ (rest_gain * (q_rest - q))
        m = float(np.max(np.abs(dq)))
        if m > max_step_rad:
            dq *= max_step_rad / m
        q = np.clip(q + dq, lower, upper)
    return DLSResult(q, pe, re, False, max_iter)


def arm_limits(side: str) -> tuple[np.ndarray, np.ndarray]:
    """(lower (7,), upper (7,)) joint limits of the arm in its own joint coordinates (rad)."""
    del side  # mirrored axes make the limits identical in joint coordinates
    return np.array(ARM_LOWER_RIGHT), np.array(ARM_UPPER_RIGHT)


