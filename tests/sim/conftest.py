"""Fixtures for the simulator tests: a minimal kinematic gripper stand-in and shared episodes."""

from __future__ import annotations

import pytest
from sim_helpers import StandInArm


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
