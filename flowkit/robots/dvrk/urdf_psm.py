"""The PSM as a :class:`~flowkit.robots.kinematic_tree.KinematicTree` (one link per DH frame) and its URDF.

Link frames equal the DH frames exactly: each revolute DH row becomes a joint whose origin is
``RotX(alpha) TransX(a) RotZ(offset) TransZ(d)`` and whose motion is RotZ(q); the prismatic row's origin is
``RotX(alpha) TransX(a) RotZ(theta) TransZ(offset)`` with motion TransZ(q). Primitive shapes: a cylinder
shaft through the RCM, a clevis, and two box jaw branches (so the opening is visible and grasps collide).
"""

from __future__ import annotations

import numpy as np

from flowkit.robots.dvrk.configuration_dvrk import PSM_LOWER, PSM_UPPER
from flowkit.robots.dvrk.kinematics_psm import PSM_DH, R_6_TIP
from flowkit.robots.kinematic_tree import KinematicTree, Shape, TreeJoint, jaw_joints, segment_cylinder
from flowkit.robots.transforms import make_T, rot_x, rot_z, trans

SHAFT_RADIUS_M = 0.0042
SHAFT_RGBA = (0.15, 0.15, 0.17, 1.0)
METAL_RGBA = (0.78, 0.78, 0.8, 1.0)
LINKS = ("yaw_link", "pitch_link", "insertion_link", "shaft_link", "wrist_pitch_link", "wrist_yaw_link")


def psm_tree(jaw_length_m: float = 0.010) -> KinematicTree:
    """The PSM kinematic tree rooted at the RCM frame ``rcm``; tool-tip link ``tip``; jaws ``jaw_a/b``."""
    joints = []
    parent = "rcm"
    for row, child, lo, hi in zip(PSM_DH, LINKS, PSM_LOWER, PSM_UPPER):
        if row.kind == "R":
            origin = rot_x(row.alpha) @ trans(row.a) @ rot_z(row.offset) @ trans(z=row.d)
            kind = "revolute"
        else:
            origin = rot_x(row.alpha) @ trans(row.a) @ rot_z(row.theta) @ trans(z=row.offset)
            kind = "prismatic"
        shapes: tuple[Shape, ...] = ()
        if child == "shaft_link":
            # frame 4 sits at the wrist-pitch point, z along the shaft toward the tip
            shapes = (
                segment_cylinder((0, 0, -PSM_DH[3].d), (0, 0, -0.004), SHAFT_RADIUS_M, rgba=SHAFT_RGBA),
                Shape(kind="box", size=(0.05, 0.07, 0.06), T_link_shape=trans(z=-PSM_DH[3].d - 0.03),
                      rgba=(0.3, 0.45, 0.75, 1.0), collide=False),
            )
        elif child == "wrist_pitch_link":
            shapes = (segment_cylinder((0, 0, 0), (PSM_DH[5].a, 0, 0), 0.0028, rgba=METAL_RGBA),)
        joints.append(TreeJoint(name=row.name, kind=kind, parent=parent, child=child, origin=origin,
                                lower=lo, upper=hi, shapes=shapes, mass_kg=0.05))
        parent = child
    joints.append(TreeJoint(name="tip_fixed", kind="fixed", parent=parent, child="tip",
                            origin=make_T(R_6_TIP, np.zeros(3)), mass_kg=0.001))
    joints += jaw_joints("tip", jaw_length_m, PSM_LOWER[6], PSM_UPPER[6], rgba=METAL_RGBA)
    return KinematicTree("rcm", joints)


def psm_urdf(jaw_length_m: float = 0.010, robot_name: str = "psm") -> str:
    """URDF text of a PSM (base link = RCM frame; load it at T_world_rcm)."""
    return psm_tree(jaw_length_m).to_urdf(robot_name)
