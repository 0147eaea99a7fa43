"""Helpers shared by the simulator tests (imported by name: ``conftest`` is ambiguous when tests/sim and
tests/robots run together)."""

from __future__ import annotations

import numpy as np


class StandInArm:
    """A floating jaw with the slice of the ``flowkit.robots.Arm`` interface the grasp logic reads."""

    def __init__(self, T_world_tip: np.ndarray, jaw_length_m: float = 0.01):
        self.T = np.array(T_world_tip, dtype=float)
        self.L = jaw_length_m
        self.jaw_closed = False

    @property
    def joint_positions(self) -> np.ndarray:
        """Stands in for the joints: the pose and the jaw state (changes whenever the jaw moves)."""
        return np.append(self.T.ravel(), float(self.jaw_closed))

    def tip_pose(self) -> np.ndarray:
        return self.T.copy()

    def jaw_midpoint_world(self) -> np.ndarray:
        return self.T[:3, 3] + 0.5 * self.L * self.T[:3, 2]

    def place_midpoint(self, point_world_m) -> None:
        """Move so that the jaw midpoint is at ``point_world_m`` (orientation kept)."""
        self.T[:3, 3] = np.asarray(point_world_m, float) - 0.5 * self.L * self.T[:3, 2]


def down_pose(point_world_m) -> np.ndarray:
    """Tip pose pointing straight down (tip z = -world z) with the jaw midpoint at the point."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(point_world_m, float) + np.array([0.0, 0.0, 0.005])
    return T
