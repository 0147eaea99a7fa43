"""Fixtures for the simulator tests: a minimal kinematic gripper stand-in and shared episodes."""

from __future__ import annotations

import numpy as np
import pytest


class StandInArm:
    """A floating jaw with the slice of the ``flowkit.robots.Arm`` interface the grasp logic reads."""

    def __init__(self, T_world_tip: np.ndarray, jaw_length_m: float = 0.01):
        self.T = np.array(T_world_tip, dtype=float)
        self.L = jaw_length_m
        self.jaw_closed = False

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


@pytest.fixture
def stand_in_arm():
    return StandInArm


@pytest.fixture(scope="session")
def tiny_camera():
    from flowkit.sim.camera import StereoCameraConfig

    return StereoCameraConfig(width=128, height=96)


@pytest.fixture(scope="session")
def reveal_success(tiny_camera):
    """One full scripted single_reveal episode at low resolution (shared: it is the slowest piece)."""
    from flowkit.sim.episode import EpisodeConfig, run_episode

    return run_episode(EpisodeConfig(task="single_reveal", seed=1, camera=tiny_camera, fps=6.0))
