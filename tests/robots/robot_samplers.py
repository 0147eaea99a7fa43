"""Reachable-target samplers shared by the robot tests and benchmarks/bench_ik.py."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from flowkit.robots.lapsurgie.kinematics_instrument import grip_tip
from flowkit.robots.transforms import make_T


def sample_psm_joints(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 6) random PSM joints strictly inside the limits (insertion >= 3 cm so the wrist is in front of
    the RCM)."""
    from flowkit.robots.dvrk.kinematics_psm import LOWER, UPPER

    lo, hi = LOWER * 0.95, UPPER * 0.95
    lo[2], hi[2] = 0.03, 0.235
    return rng.uniform(lo, hi, size=(n, 6))


def sample_lapsurgie_targets(arm, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """n reachable T_world_tip for a LapSurgie arm: shafts through the port within 12 deg of the home shaft,
    insertion within +-3 cm of home, wrist angles within +-0.6 rad."""
    port = arm.remote_center_world()
    inst = arm.cfg.instrument
    p0, d0 = arm.shaft_axis_world(arm._q_home)
    T_home_grip = arm.T_world_torso @ arm.tree.forward(arm._q_by_name(arm._q_home))["grip"]
    R0 = T_home_grip[:3, :3]
    depth0 = float((p0 + inst.grip_to_wrist_m * d0 - port) @ d0)
    out = []
    for _ in range(n):
        R = R0 @ Rotation.from_rotvec(rng.uniform(-1, 1, 3) * np.radians([12, 12, 20])).as_matrix()
        depth = depth0 + rng.uniform(-0.03, 0.03)
        z = R[:, 2]
        T_grip = make_T(R, port - (inst.grip_to_wrist_m - depth) * z)
        out.append(T_grip @ grip_tip(rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), inst))
    return out
