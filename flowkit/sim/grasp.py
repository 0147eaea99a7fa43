"""Grasping by constraint: what a closing jaw holds and how it is held.

Each arm gets a kinematic *jaw proxy*: a massless, collision-free body that follows the arm's jaw midpoint
(and tip orientation) every physics step. A rigid object between the jaws when they close is fixed to the
proxy with a ``JOINT_FIXED`` constraint; the soft-body nodes near the jaw are pinned to it with
``createSoftBodyAnchor``. Opening the jaw removes the constraint / anchors. Going through a proxy keeps the
grasp independent of how an embodiment mirrors its joints into pybullet.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from flowkit.errors import ConfigError
from flowkit.sim.world import SceneObject, SimWorld


@dataclass(frozen=True, kw_only=True)
class GraspConfig:
    """When a closing jaw counts as holding an object."""

    rigid_tolerance_m: float = 0.003
    """A rigid object is grasped when its centreline passes within (its radius +) this of the jaw midpoint."""
    soft_radius_m: float = 0.007
    """Soft nodes within this of the jaw midpoint are anchored (at least ``soft_min_nodes`` nearest)."""
    soft_max_reach_m: float = 0.010
    """No soft node within this of the jaw midpoint: nothing is grasped."""
    soft_min_nodes: int = 2
    """Anchor at least this many nearest nodes when the sheet is within reach."""
    contact_radius_m: float = 0.006
    """GT contact: a tracked point within this of the jaw midpoint of a jaw that holds its object."""

    def __post_init__(self) -> None:
        for name in ("rigid_tolerance_m", "soft_radius_m", "soft_max_reach_m", "contact_radius_m"):
            v = getattr(self, name)
            if not 0.0 < v < 0.05:
                raise ConfigError(f"GraspConfig.{name} = {v!r}; give metres in (0, 0.05)")
        if self.soft_min_nodes < 1:
            raise ConfigError(f"GraspConfig.soft_min_nodes = {self.soft_min_nodes!r}; must be >= 1")


def _quat_xyzw(R: np.ndarray) -> list[float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method; called every physics step)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    q = np.asarray(q)
    return (q / np.linalg.norm(q)).tolist()


@dataclass
class Grasp:
    """One held object: which, where (world point at grasp time) and the pybullet handles."""

    object_name: str
    grasp_point_world_m: np.ndarray
    constraint_ids: list[int] = field(default_factory=list)
    anchored_nodes: list[int] = field(default_factory=list)
    arc_param: float | None = None
    """Rigid objects with a centreline: grasp position along it in [0, 1] (needle: tail 0, tip 1)."""
    co_holders: tuple[str, ...] = ()
    """Arms that held the same object when this grasp began (set by the episode loop): a handover's giver."""


class Grasper:
    """Attaches and detaches objects for one arm as its jaw closes and opens."""

    def __init__(self, world: SimWorld, arm, config: GraspConfig):
        self.world = world
        self.arm = arm
        self.config = config
        cid = world.client_id
        self.proxy_id = p.createMultiBody(0.0, -1, -1, basePosition=[0, 0, 0], physicsClientId=cid)
        self.grasp: Grasp | None = None
        self._was_closed = bool(arm.jaw_closed)
        self._synced_joints: np.ndarray | None = None
        self._T_proxy: np.ndarray | None = None
        self.sync()

    @property
    def holding(self) -> str | None:
        """Name of the held object, or None."""
        return None if self.grasp is None else self.grasp.object_name

    def proxy_pose(self) -> np.ndarray:
        """(4, 4) world pose the proxy follows: tip orientation, origin at the jaw midpoint."""
        T = np.array(self.arm.tip_pose(), dtype=np.float64)
        T[:3, 3] = self.arm.jaw_midpoint_world()
        return T

    def sync(self) -> None:
        """Move the proxy to the arm and attach/detach on jaw transitions. Call before every physics step.

        The arm moves only on control steps (several physics steps apart), so the proxy is moved only when
        the arm's joints changed since the last call (the proxy is static between moves).
        """
        q = np.asarray(self.arm.joint_positions, dtype=np.float64)
        if self._synced_joints is None or not np.array_equal(q, self._synced_joints):
            self._T_proxy = self.proxy_pose()
            p.resetBasePositionAndOrientation(
                self.proxy_id, self._T_proxy[:3, 3].tolist(), _quat_xyzw(self._T_proxy[:3, :3]),
                physicsClientId=self.world.client_id,
            )
            self._synced_joints = q
        T = self._T_proxy
        closed = bool(self.arm.jaw_closed)
        if closed and not self._was_closed:
            self._try_attach(T)
        elif not closed and self._was_closed:
            self.release()
        self._was_closed = closed

    # --- attach / detach ---------------------------------------------------------------------------------
    def _try_attach(self, T_world_proxy: np.ndarray) -> None:
        mid = T_world_proxy[:3, 3]
        best: tuple[float, SceneObject] | None = None
        for obj in self.world.objects.values():
            if not obj.graspable:
                continue
            d = self._distance(obj, mid)
            if d is not None and (best is None or d < best[0]):
                best = (d, obj)
        if best is None:
            return
        obj = best[1]
        cid = self.world.client_id
        if obj.kind == "rigid":
            T_world_obj = self.world.body_pose(obj.body_id)
            T_proxy_obj = np.linalg.inv(T_world_proxy) @ T_world_obj
            c = p.createConstraint(
                self.proxy_id, -1, obj.body_id, -1, p.JOINT_FIXED, [0, 0, 0],
                parentFramePosition=T_proxy_obj[:3, 3].tolist(), childFramePosition=[0, 0, 0],
                parentFrameOrientation=_quat_xyzw(T_proxy_obj[:3, :3]), physicsClientId=cid,
            )
            p.changeConstraint(c, maxForce=20.0, physicsClientId=cid)
            line = obj.centerline_body_m @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
            k = int(np.argmin(np.linalg.norm(line - mid, axis=1)))
            self.grasp = Grasp(
                object_name=obj.name, grasp_point_world_m=line[k].copy(), constraint_ids=[c],
                arc_param=k / max(len(line) - 1, 1),
            )
        else:
            nodes = self.world.object_points_world(obj)
            d = np.linalg.norm(nodes - mid, axis=1)
            order = np.argsort(d)
            chosen = [int(i) for i in order if d[i] <= self.config.soft_radius_m]
            if len(chosen) < self.config.soft_min_nodes:
                chosen = [int(i) for i in order[: self.config.soft_min_nodes] if d[i] <= self.config.soft_max_reach_m]
            T_inv = np.linalg.inv(T_world_proxy)
            ids = []
            for i in chosen:
                local = T_inv[:3, :3] @ nodes[i] + T_inv[:3, 3]
                body, node = obj.locate_node(i)
                ids.append(p.createSoftBodyAnchor(body, node, self.proxy_id, -1, local.tolist(), physicsClientId=cid))
            self.grasp = Grasp(
                object_name=obj.name, grasp_point_world_m=nodes[chosen].mean(axis=0), constraint_ids=ids,
                anchored_nodes=chosen,
            )

    def _distance(self, obj: SceneObject, mid: np.ndarray) -> float | None:
        """Distance from the jaw midpoint to the object when it is within grasp reach, else None."""
        if obj.kind == "rigid":
            if obj.centerline_body_m is None:
                return None
            T = self.world.body_pose(obj.body_id)
            line = obj.centerline_body_m @ T[:3, :3].T + T[:3, 3]
            d = float(np.min(np.linalg.norm(line - mid, axis=1))) - obj.grasp_radius_m
            return d if d <= self.config.rigid_tolerance_m else None
        d = float(np.min(np.linalg.norm(self.world.object_points_world(obj) - mid, axis=1)))
        return d if d <= self.config.soft_max_reach_m else None

    def release(self) -> None:
        """Remove every constraint/anchor of the current grasp (no-op when holding nothing)."""
        if self.grasp is None:
            return
        for c in self.grasp.constraint_ids:
            p.removeConstraint(c, physicsClientId=self.world.client_id)
        self.grasp = None
