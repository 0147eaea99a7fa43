"""Scene pieces shared by the tasks: the tissue bed, the suture needle, a target marker."""

from __future__ import annotations

import itertools

import numpy as np
import pybullet as p

from flowkit.sim import assets
from flowkit.sim.world import SceneObject, SimWorld

#: Half extents of the tissue bed box, metres; its top face is the scene's z = 0 plane.
BED_HALF_EXTENTS_M = (0.15, 0.15, 0.005)


def add_tissue_bed(world: SimWorld, rng: np.random.Generator, center_world_m: np.ndarray) -> int:
    """A static textured box whose top face is at ``center_world_m[2]``; returns its body id."""
    c = np.asarray(center_world_m, float)
    return world.add_box(
        BED_HALF_EXTENTS_M, (c[0], c[1], c[2] - BED_HALF_EXTENTS_M[2]),
        texture=("bed", int(rng.integers(1 << 30))),
    )


#: Needle geometry: a 3/8 circle (135 degrees) of radius 12 mm, wire radius 0.7 mm (large needle).
NEEDLE_RADIUS_M = 0.012
NEEDLE_ARC_RAD = 0.75 * np.pi
NEEDLE_WIRE_M = 0.0007


def add_needle(
    world: SimWorld, rng: np.random.Generator, position_world_m, yaw_rad: float, *, n_points: int = 96
) -> SceneObject:
    """A rigid curved needle lying flat (arc in a horizontal plane): compound of capsules plus a tube mesh.

    The body frame's origin is the arc centre; the arc runs from angle 0 (tail, s = 0) to
    ``NEEDLE_ARC_RAD`` (tip, s = 1) about body z. Tracked surface points are sampled on the tube.
    """
    cid = world.client_id
    n_seg = 9
    line = assets.arc_points(NEEDLE_RADIUS_M, NEEDLE_ARC_RAD, n_seg + 1)
    positions, orientations = [], []
    for a, b in itertools.pairwise(line):
        mid, d = 0.5 * (a + b), b - a
        yaw = np.arctan2(d[1], d[0])
        # A capsule's axis is its local z: rotate z onto the segment direction (pitch 90 deg, then yaw).
        orientations.append(p.getQuaternionFromEuler([0.0, np.pi / 2, yaw]))
        positions.append(mid.tolist())
    seg_len = float(np.linalg.norm(line[1] - line[0]))
    col = p.createCollisionShapeArray(
        [p.GEOM_CAPSULE] * n_seg, radii=[NEEDLE_WIRE_M] * n_seg, lengths=[seg_len] * n_seg,
        collisionFramePositions=positions, collisionFrameOrientations=orientations, physicsClientId=cid,
    )
    mesh = assets.arc_tube_obj(NEEDLE_RADIUS_M, NEEDLE_ARC_RAD, NEEDLE_WIRE_M)
    vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh), physicsClientId=cid)
    pos = np.asarray(position_world_m, float)
    body = p.createMultiBody(
        0.002, col, vis, basePosition=pos.tolist(), baseOrientation=p.getQuaternionFromEuler([0, 0, yaw_rad]),
        physicsClientId=cid,
    )
    p.changeVisualShape(body, -1, textureUniqueId=world.texture("needle", int(rng.integers(1 << 30))),
                        physicsClientId=cid)
    p.changeDynamics(body, -1, lateralFriction=0.8, spinningFriction=0.001, rollingFriction=0.001,
                     linearDamping=0.2, angularDamping=0.2, physicsClientId=cid)
    # Surface samples: points on the tube around the centreline at random angles.
    s = np.linspace(0.0, 1.0, n_points)
    ang = s * NEEDLE_ARC_RAD
    radial = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    phi = rng.uniform(0, 2 * np.pi, size=n_points)
    offs = NEEDLE_WIRE_M * (np.cos(phi)[:, None] * radial + np.sin(phi)[:, None] * np.array([0, 0, 1.0]))
    surface = NEEDLE_RADIUS_M * radial + offs
    obj = SceneObject(
        name="needle", body_id=body, kind="rigid", surface_points_body_m=surface,
        centerline_body_m=assets.arc_points(NEEDLE_RADIUS_M, NEEDLE_ARC_RAD, 101), grasp_radius_m=NEEDLE_WIRE_M,
    )
    return world.register(obj)


def needle_frame_at(world: SimWorld, needle: SceneObject, s: float) -> tuple[np.ndarray, np.ndarray]:
    """World (point (3,), unit tangent (3,)) of the needle centreline at arc parameter ``s`` in [0, 1]."""
    T = world.body_pose(needle.body_id)
    a = s * NEEDLE_ARC_RAD
    pt = T[:3, :3] @ np.array([NEEDLE_RADIUS_M * np.cos(a), NEEDLE_RADIUS_M * np.sin(a), 0.0]) + T[:3, 3]
    tan = T[:3, :3] @ np.array([-np.sin(a), np.cos(a), 0.0])
    return pt, tan


def needle_centroid(world: SimWorld, needle: SceneObject) -> np.ndarray:
    """(3,) world centroid of the needle centreline."""
    T = world.body_pose(needle.body_id)
    return (needle.centerline_body_m @ T[:3, :3].T + T[:3, 3]).mean(axis=0)


def add_target_marker(world: SimWorld, position_world_m, radius_m: float = 0.003) -> int:
    """A flat green disc (visual only, no collision) marking a target on the tissue."""
    cid = world.client_id
    vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius_m, length=0.0004, rgbaColor=[0.1, 0.8, 0.2, 1],
                              physicsClientId=cid)
    return p.createMultiBody(0.0, -1, vis, basePosition=list(position_world_m), physicsClientId=cid)
