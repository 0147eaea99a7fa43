"""The pybullet world: one headless physics client, scene bodies, soft sheets and stability monitoring.

All positions are in the world frame (z up, metres). A :class:`SimWorld` owns its client; close it (or use
it as a context manager) so parallel workers do not leak clients.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Self

import numpy as np
import pybullet as p

from flowkit.errors import ConfigError, FlowkitError
from flowkit.sim import assets


class SimulationUnstableError(FlowkitError):
    """A soft body exploded (NaN or a node faster than the configured bound)."""


@dataclass(frozen=True, kw_only=True)
class PhysicsConfig:
    """Time stepping and soft-body material of the simulator."""

    dt_s: float = 1.0 / 240.0
    """Physics time step, seconds. Soft sheets are stable at 1/240 with the default material."""
    gravity_m_s2: float = 9.81
    """Magnitude of gravity along world -z."""
    max_node_speed_m_s: float = 1.5
    """A soft node faster than this counts as an explosion (tools move at a few cm/s)."""
    spring_stiffness: float = 15.0
    """Mass-spring elastic stiffness of soft sheets (pybullet ``springElasticStiffness``)."""
    spring_damping: float = 0.05
    """Mass-spring damping (``springDampingStiffness``)."""
    bending_stiffness: float = 0.8
    """Bending-spring stiffness (``springBendingStiffness``)."""
    sheet_mass_kg: float = 0.05
    """Total mass of a soft sheet. Stiffness / mass above ~800 explodes at dt = 1/240 (measured)."""

    def __post_init__(self) -> None:
        if not 1e-4 <= self.dt_s <= 1.0 / 60.0:
            raise ConfigError(f"PhysicsConfig.dt_s = {self.dt_s!r}; give seconds in [1e-4, 1/60]")
        for name in ("max_node_speed_m_s", "spring_stiffness", "sheet_mass_kg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PhysicsConfig.{name} = {getattr(self, name)!r}; must be > 0")
        if self.spring_stiffness / self.sheet_mass_kg > 800.0:
            raise ConfigError(
                f"PhysicsConfig spring_stiffness / sheet_mass_kg = "
                f"{self.spring_stiffness / self.sheet_mass_kg:.0f} > 800 explodes at small time steps; "
                "lower spring_stiffness or raise sheet_mass_kg"
            )


@dataclass(kw_only=True)
class SceneObject:
    """A body in the scene that the tasks and the ground truth know about.

    ``surface_points_body_m``: (M, 3) sampled surface points in the body frame (rigid objects), the
    points whose tracks are written to ``gt/``. ``centerline_body_m``: (C, 3) points used to decide whether
    the jaw holds the object (rigid). ``grasp_radius_m``: half-thickness added to the centreline distance.
    For soft bodies the nodes are the tracked points. A soft object may consist of several soft bodies
    (``part_body_ids``, e.g. the two halves of a shell that meet at an opening): its nodes are the parts'
    nodes concatenated in that order, and ``body_id`` is the first part.
    """

    name: str
    body_id: int
    kind: Literal["rigid", "soft"]
    surface_points_body_m: np.ndarray | None = None
    centerline_body_m: np.ndarray | None = None
    grasp_radius_m: float = 0.0
    num_nodes: int = 0
    graspable: bool = True
    part_body_ids: tuple[int, ...] = ()
    part_num_nodes: tuple[int, ...] = ()

    @property
    def body_ids(self) -> tuple[int, ...]:
        """Every pybullet body of the object (segmentation ids): the parts, or just ``body_id``."""
        return self.part_body_ids or (self.body_id,)

    def locate_node(self, index: int) -> tuple[int, int]:
        """(soft body id, node index in that body) of the object's node ``index`` (concatenated order)."""
        if not self.part_body_ids:
            return self.body_id, int(index)
        i = int(index)
        for body, n in zip(self.part_body_ids, self.part_num_nodes):
            if i < n:
                return body, i
            i -= n
        raise IndexError(f"{self.name}: node {index} out of range ({sum(self.part_num_nodes)} nodes)")


@dataclass
class SimWorld:
    """A headless pybullet client with helpers to build surgical scenes."""

    deformable: bool
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    client_id: int = -1
    objects: dict[str, SceneObject] = field(default_factory=dict)
    time_s: float = 0.0
    _prev_nodes: dict[int, np.ndarray] = field(default_factory=dict)
    max_node_speed_seen_m_s: float = 0.0

    def __post_init__(self) -> None:
        self.client_id = p.connect(p.DIRECT)
        flags = p.RESET_USE_DEFORMABLE_WORLD if self.deformable else 0
        p.resetSimulation(flags, physicsClientId=self.client_id)
        p.setGravity(0.0, 0.0, -self.physics.gravity_m_s2, physicsClientId=self.client_id)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics.dt_s, numSubSteps=1, physicsClientId=self.client_id
        )
        self._textures: dict[tuple[str, int], int] = {}

    # --- lifetime ----------------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self.client_id >= 0:
            try:
                p.disconnect(physicsClientId=self.client_id)
            except p.error:
                pass
            self.client_id = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- building ----------------------------------------------------------------------------------------
    def texture(self, kind: str, seed: int) -> int:
        """pybullet texture id of a procedural texture (``assets.TEXTURE_PALETTES`` kind)."""
        key = (kind, int(seed))
        if key not in self._textures:
            path = assets.texture_png(kind, int(seed))
            self._textures[key] = p.loadTexture(str(path), physicsClientId=self.client_id)
        return self._textures[key]

    def add_box(
        self, half_extents_m, position_world_m, *, rgba=(1, 1, 1, 1), texture: tuple[str, int] | None = None,
        mass_kg: float = 0.0, collide: bool = True, visual: bool = True,
    ) -> int:
        """A box body (static when ``mass_kg`` is 0); returns its body id."""
        cid = self.client_id
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents_m), physicsClientId=cid) if collide else -1
        vis = (
            p.createVisualShape(p.GEOM_BOX, halfExtents=list(half_extents_m), rgbaColor=list(rgba), physicsClientId=cid)
            if visual else -1
        )
        body = p.createMultiBody(mass_kg, col, vis, basePosition=list(position_world_m), physicsClientId=cid)
        if texture is not None and visual:
            p.changeVisualShape(body, -1, textureUniqueId=self.texture(*texture), physicsClientId=cid)
        return body

    def add_mesh(
        self, obj_path, position_world_m, *, orientation_xyzw=(0, 0, 0, 1), texture: tuple[str, int] | None = None,
        rgba=(1, 1, 1, 1), mass_kg: float = 0.0, collision: bool = True,
    ) -> int:
        """A body with a visual OBJ mesh and (optionally) its convex hull as collision shape."""
        cid = self.client_id
        vis = p.createVisualShape(
            p.GEOM_MESH, fileName=str(obj_path), rgbaColor=list(rgba), physicsClientId=cid
        )
        col = p.createCollisionShape(p.GEOM_MESH, fileName=str(obj_path), physicsClientId=cid) if collision else -1
        body = p.createMultiBody(
            mass_kg, col, vis, basePosition=list(position_world_m), baseOrientation=list(orientation_xyzw),
            physicsClientId=cid,
        )
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=self.texture(*texture), physicsClientId=cid)
        return body

    def add_soft_sheet(
        self, name: str, obj_path, position_world_m, *, texture: tuple[str, int], friction: float = 0.6,
        mass_kg: float | None = None, register: bool = True,
    ) -> SceneObject:
        """Load a triangulated sheet as a mass-spring soft body (needs a deformable world).

        ``mass_kg``: total mass (default ``PhysicsConfig.sheet_mass_kg``); keep the stiffness / mass ratio of
        the default material when a sheet is split into parts. ``register=False`` returns the body without
        adding it to the scene (parts of :meth:`add_soft_object`).
        """
        if not self.deformable:
            raise ConfigError("add_soft_sheet needs SimWorld(deformable=True) (RESET_USE_DEFORMABLE_WORLD)")
        ph = self.physics
        body = p.loadSoftBody(
            str(obj_path), basePosition=list(position_world_m), scale=1.0,
            mass=ph.sheet_mass_kg if mass_kg is None else mass_kg,
            useNeoHookean=0, useBendingSprings=1, useMassSpring=1,
            springElasticStiffness=ph.spring_stiffness, springDampingStiffness=ph.spring_damping,
            springBendingStiffness=ph.bending_stiffness, useSelfCollision=0, frictionCoeff=friction,
            useFaceContact=0, collisionMargin=0.001, physicsClientId=self.client_id,
        )
        p.changeVisualShape(
            body, -1, textureUniqueId=self.texture(*texture), flags=p.VISUAL_SHAPE_DOUBLE_SIDED,
            physicsClientId=self.client_id,
        )
        # A resting sheet would otherwise fall asleep and ignore the anchors of a later grasp.
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=self.client_id)
        nodes = self.soft_nodes(body)
        obj = SceneObject(name=name, body_id=body, kind="soft", num_nodes=len(nodes))
        if register:
            self.objects[name] = obj
        self._prev_nodes[body] = nodes
        return obj

    def add_soft_object(self, name: str, parts: list[SceneObject]) -> SceneObject:
        """Register soft bodies made by ``add_soft_sheet(..., register=False)`` as one object ``name``."""
        if not parts or any(q.kind != "soft" for q in parts):
            raise ConfigError(f"add_soft_object({name!r}) needs one or more soft parts")
        obj = SceneObject(
            name=name, body_id=parts[0].body_id, kind="soft", num_nodes=sum(q.num_nodes for q in parts),
            part_body_ids=tuple(q.body_id for q in parts), part_num_nodes=tuple(q.num_nodes for q in parts),
        )
        self.objects[name] = obj
        return obj

    def register(self, obj: SceneObject) -> SceneObject:
        """Add a rigid :class:`SceneObject` built by a task."""
        self.objects[obj.name] = obj
        return obj

    def anchor_nodes_to_body(self, soft_body: int, node_indices, body: int) -> list[int]:
        """Pin soft nodes to ``body`` where they are now (e.g. an edge of a flap to the tissue bed)."""
        nodes = self.soft_nodes(soft_body)
        T = self.body_pose(body)
        T_inv = np.linalg.inv(T)
        ids = []
        for i in node_indices:
            local = T_inv[:3, :3] @ nodes[int(i)] + T_inv[:3, 3]
            ids.append(
                p.createSoftBodyAnchor(soft_body, int(i), body, -1, local.tolist(), physicsClientId=self.client_id)
            )
        return ids

    # --- state -------------------------------------------------------------------------------------------
    def soft_nodes(self, body: int) -> np.ndarray:
        """(N, 3) float64 world positions of a soft body's simulation nodes, metres."""
        _, verts = p.getMeshData(body, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=self.client_id)
        return np.asarray(verts, dtype=np.float64).reshape(-1, 3)

    def body_pose(self, body: int) -> np.ndarray:
        """(4, 4) T_world_body of a rigid body's base."""
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client_id)
        T = np.eye(4)
        T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        T[:3, 3] = pos
        return T

    def body_speed_m_s(self, body: int) -> float:
        """Linear speed of a rigid body's base, m/s."""
        v, _ = p.getBaseVelocity(body, physicsClientId=self.client_id)
        return float(np.linalg.norm(v))

    def object_points_world(self, obj: SceneObject) -> np.ndarray:
        """(M, 3) world positions of the object's tracked points (soft: all nodes of all parts)."""
        if obj.kind == "soft":
            if len(obj.body_ids) == 1:
                return self.soft_nodes(obj.body_id)
            return np.concatenate([self.soft_nodes(b) for b in obj.body_ids])
        T = self.body_pose(obj.body_id)
        return obj.surface_points_body_m @ T[:3, :3].T + T[:3, 3]

    # --- stepping ----------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client_id)
        self.time_s += n * self.physics.dt_s

    def check_stability(self, elapsed_s: float) -> float:
        """Raise :class:`SimulationUnstableError` on NaN or a node faster than the bound.

        ``elapsed_s`` is the simulated time since the previous call; returns the fastest node speed (m/s).
        """
        fastest = 0.0
        for obj in self.objects.values():
            if obj.kind != "soft":
                continue
            for body in obj.body_ids:
                nodes = self.soft_nodes(body)
                if not np.all(np.isfinite(nodes)):
                    raise SimulationUnstableError(f"soft body {obj.name}: node positions became NaN/inf")
                prev = self._prev_nodes.get(body, nodes)
                speed = float(np.max(np.linalg.norm(nodes - prev, axis=1))) / max(elapsed_s, 1e-9)
                self._prev_nodes[body] = nodes
                fastest = max(fastest, speed)
                if speed > self.physics.max_node_speed_m_s:
                    raise SimulationUnstableError(
                        f"soft body {obj.name}: a node moved at {speed:.2f} m/s "
                        f"(> PhysicsConfig.max_node_speed_m_s = {self.physics.max_node_speed_m_s})"
                    )
        self.max_node_speed_seen_m_s = max(self.max_node_speed_seen_m_s, fastest)
        return fastest
