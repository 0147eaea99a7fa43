"""Soft-body stability: no NaN and bounded node speeds over short episodes for several seeds."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.sim.episode import EpisodeConfig, run_episode


@pytest.mark.parametrize("seed", [2, 3])
def test_single_reveal_short_episode_is_stable(seed, tiny_camera):
    d = run_episode(EpisodeConfig(task="single_reveal", seed=seed, camera=tiny_camera, fps=10.0, max_frames=8))
    assert "unstable" not in d.outcome.reason
    assert np.all(np.isfinite(d.tracks_world_m))
    speeds = np.linalg.norm(np.diff(d.tracks_world_m, axis=0), axis=2) * d.config.fps
    assert speeds.max() < 0.5  # m/s; tools move a few cm/s
    assert 0 < d.max_node_speed_m_s < d.config.physics.max_node_speed_m_s


def test_full_reveal_episode_is_stable(reveal_success):
    d = reveal_success
    assert np.all(np.isfinite(d.tracks_world_m))
    assert d.max_node_speed_m_s < 1.0
