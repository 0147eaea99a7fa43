"""A small kinematic tree in pure numpy, and its URDF: one description, two consumers.

Every embodiment builds its arm as a :class:`KinematicTree` of :class:`TreeJoint` (URDF semantics: the
child link frame is ``T_parent_child = origin @ motion(q)``, ``motion`` a rotation about / translation
along ``axis``). :meth:`KinematicTree.forward` is the numpy FK and :meth:`KinematicTree.to_urdf` writes
the same tree as URDF, so the pybullet link frames equal the numpy ones by construction (tested to 1e-6 m).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from flowkit.errors import ConfigError
from flowkit.robots.transforms import trans


@dataclass(frozen=True, kw_only=True)
class Shape:
    """A primitive visual/collision shape of a link, placed by ``T_link_shape`` (4, 4).

    ``kind``: 'box' (size = full extents x, y, z in m), 'cylinder' (size = (radius, length), along the
    shape z) or 'sphere' (size = (radius,)). ``collide``: also emit a collision element.
    """

    kind: Literal["box", "cylinder", "sphere"]
    size: tuple[float, ...]
    T_link_shape: np.ndarray = field(default_factory=lambda: np.eye(4))
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    collide: bool = True


@dataclass(frozen=True, kw_only=True)
class TreeJoint:
    """A joint from link ``parent`` to link ``child``; ``origin`` (4, 4) is T_parent_jointframe at q = 0.

    ``kind`` 'revolute' (q in rad about ``axis``), 'prismatic' (q in m along ``axis``) or 'fixed'.
    ``shapes`` are attached to the child link.
    """

    name: str
    kind: Literal["revolute", "prismatic", "fixed"]
    parent: str
    child: str
    origin: np.ndarray
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    shapes: tuple[Shape, ...] = ()
    mass_kg: float = 0.05


class KinematicTree:
    """Joints in topological order (every parent link defined before use), rooted at ``base_link``."""

    def __init__(self, base_link: str, joints: list[TreeJoint], base_shapes: tuple[Shape, ...] = ()):
        self.base_link = base_link
        self.joints = list(joints)
        self.base_shapes = base_shapes
        known = {base_link}
        for j in self.joints:
            if j.parent not in known:
                raise ConfigError(f"joint {j.name}: parent link {j.parent!r} is not defined before it")
            if j.child in known:
                raise ConfigError(f"joint {j.name}: child link {j.child!r} is defined twice")
            known.add(j.child)
        self.movable = [j for j in self.joints if j.kind != "fixed"]
        self.movable_names = [j.name for j in self.movable]
        self._axes = {j.name: np.asarray(j.axis, float) / np.linalg.norm(j.axis) for j in self.joints}

    def forward(self, q_by_name: dict[str, float]) -> dict[str, np.ndarray]:
        """T_base_link (4, 4) of every link; missing movable joints are taken as 0."""
        return self.forward_with_axes(q_by_name)[0]

    def forward_with_axes(self, q_by_name: dict[str, float]) -> tuple[dict[str, np.ndarray], dict[str, tuple]]:
        """(T_base_link of every link, {movable joint: (origin (3,), unit axis (3,))} in the base frame).

        The joint axes feed geometric Jacobians: column = (axis x (p - origin), axis) for a revolute joint.
        """
        T = {self.base_link: np.eye(4)}
        axes = {}
        for j in self.joints:
            Tj = T[j.parent] @ j.origin
            if j.kind == "fixed":
                T[j.child] = Tj
                continue
            a = self._axes[j.name]
            v = float(q_by_name.get(j.name, 0.0))
            axes[j.name] = (Tj[:3, 3], Tj[:3, :3] @ a)
            M = _rodrigues(a, v) if j.kind == "revolute" else trans(*(a * v))
            T[j.child] = Tj @ M
        return T, axes

    def to_urdf(self, robot_name: str) -> str:
        """URDF text of the tree (primitive shapes, small inertias); exact to ~1e-15 in the origins."""
        out = [f'<?xml version="1.0"?>\n<robot name="{robot_name}">']
        colors: dict[tuple, str] = {}

        def material(rgba):
            if rgba not in colors:
                colors[rgba] = f"mat{len(colors)}"
                out.append(f'  <material name="{colors[rgba]}"><color rgba="{_f(rgba)}"/></material>')
            return colors[rgba]

        for shapes in [self.base_shapes] + [j.shapes for j in self.joints]:
            for s in shapes:
                material(s.rgba)
        out.append(_link_xml(self.base_link, self.base_shapes, 0.1, colors))
        for j in self.joints:
            out.append(_link_xml(j.child, j.shapes, j.mass_kg, colors))
            xyz, rpy = _xyz_rpy(j.origin)
            lines = [f'  <joint name="{j.name}" type="{j.kind}">', f'    <parent link="{j.parent}"/>',
                     f'    <child link="{j.child}"/>', f'    <origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/>']
            if j.kind != "fixed":
                lines.append(f'    <axis xyz="{_f(self._axes[j.name])}"/>')
                lines.append(f'    <limit lower="{_f([j.lower])}" upper="{_f([j.upper])}" effort="100" '
                             f'velocity="10"/>')
            lines.append("  </joint>")
            out.extend(lines)
        out.append("</robot>\n")
        return "\n".join(out)


def _rodrigues(a: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = a
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s, 0.0],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s, 0.0],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _f(vals) -> str:
    return " ".join(repr(float(v)) for v in vals)


def _xyz_rpy(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # URDF rpy is fixed-axis x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll) == scipy extrinsic "xyz".
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock is fine: any exact decomposition will do
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    return T[:3, 3], rpy


def _link_xml(name: str, shapes: tuple[Shape, ...], mass_kg: float, colors: dict) -> str:
    inertia = max(mass_kg, 1e-3) * 1e-4
    lines = [f'  <link name="{name}">',
             (f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass_kg!r}"/>'
              f'<inertia ixx="{inertia!r}" ixy="0" ixz="0" iyy="{inertia!r}" iyz="0" izz="{inertia!r}"/></inertial>')]
    for s in shapes:
        xyz, rpy = _xyz_rpy(s.T_link_shape)
        if s.kind == "box":
            geom = f'<box size="{_f(s.size)}"/>'
        elif s.kind == "cylinder":
            geom = f'<cylinder radius="{s.size[0]!r}" length="{s.size[1]!r}"/>'
        else:
            geom = f'<sphere radius="{s.size[0]!r}"/>'
        origin = f'<origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/>'
        lines.append(f'    <visual>{origin}<geometry>{geom}</geometry>'
                     f'<material name="{colors[s.rgba]}"/></visual>')
        if s.collide:
            lines.append(f"    <collision>{origin}<geometry>{geom}</geometry></collision>")
    lines.append("  </link>")
    return "\n".join(lines)


def segment_cylinder(p0: np.ndarray, p1: np.ndarray, radius_m: float, **kw) -> Shape:
    """A cylinder Shape from link-frame point ``p0`` to ``p1`` (both (3,), metres)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    L = float(np.linalg.norm(d))
    z = d / L
    a = np.cross([0.0, 0.0, 1.0], z)
    s = np.linalg.norm(a)
    T = np.eye(4)
    if s > 1e-12:
        T[:3, :3] = Rotation.from_rotvec(a / s * math.atan2(s, z[2])).as_matrix()
    elif z[2] < 0:
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = 0.5 * (p0 + p1)
    return Shape(kind="cylinder", size=(radius_m, L), T_link_shape=T, **kw)


def jaw_joints(parent: str, jaw_length_m: float, jaw_lower_rad: float, jaw_upper_rad: float,
               rgba: tuple[float, float, float, float] = (0.78, 0.78, 0.8, 1.0),
               mass_kg: float = 0.002) -> list[TreeJoint]:
    """The two jaw-branch joints ``jaw_a`` / ``jaw_b`` under the tool-tip link ``parent``.

    Each takes half the jaw angle about the tip x axis (the hinge): branch a opens toward +y of the tip
    frame, b toward -y. Each branch is a thin collision box from the pivot along the branch z.
    """

    def shapes(side: float) -> tuple[Shape, ...]:
        L = jaw_length_m
        return (Shape(kind="box", size=(0.0024, 0.0012, L), T_link_shape=trans(0.0, side * 0.0006, 0.5 * L),
                      rgba=rgba),)

    lo, hi = jaw_lower_rad / 2, jaw_upper_rad / 2
    return [
        TreeJoint(name="jaw_a", kind="revolute", parent=parent, child="jaw_a", origin=np.eye(4),
                  axis=(-1.0, 0.0, 0.0), lower=lo, upper=hi, shapes=shapes(+1.0), mass_kg=mass_kg),
        TreeJoint(name="jaw_b", kind="revolute", parent=parent, child="jaw_b", origin=np.eye(4),
                  axis=(1.0, 0.0, 0.0), lower=lo, upper=hi, shapes=shapes(-1.0), mass_kg=mass_kg),
    ]
