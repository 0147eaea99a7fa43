"""Shared fixtures: one small dataset written once per test session (copy it before mutating)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.writer import write_dataset
from tests.dataset.synthetic import make_episode

REPO_ID = "flowkit/test"
# Tests run on 2 shared cores: encode the two streams in-process, no process pool.
TEST_CFG = DatasetWriterConfig(parallel_encoding=False)


@pytest.fixture(scope="session")
def action_dataset(tmp_path_factory) -> Path:
    """Two episodes (rec_a, rec_b) with action labels; treat as read-only."""
    root = tmp_path_factory.mktemp("ds") / "actions"
    cfg = DatasetWriterConfig(parallel_encoding=False, include_actions=True)
    episodes = [
        make_episode("rec_a", seed=0, with_actions=True),
        make_episode("rec_b", seed=1, with_actions=True, task="suture"),
    ]
    write_dataset(root, REPO_ID, episodes, cfg)
    return root


@pytest.fixture(scope="session")
def kinematic_dataset(tmp_path_factory) -> Path:
    """Two episodes from a "dvrk" recording with kinematics, written with the default config (so with
    observation.state/action and robot_type); treat as read-only."""
    root = tmp_path_factory.mktemp("ds") / "kinematic"
    episodes = [make_episode(f"rec_{i}", seed=i, with_actions=True, robot_type="dvrk") for i in range(2)]
    write_dataset(root, REPO_ID, episodes, TEST_CFG)
    return root


@pytest.fixture(scope="session")
def plain_dataset(tmp_path_factory) -> Path:
    """Two episodes (rec_a, rec_b), default config; treat as read-only."""
    root = tmp_path_factory.mktemp("ds") / "plain"
    write_dataset(root, REPO_ID, [make_episode("rec_a", seed=0), make_episode("rec_b", seed=1)], TEST_CFG)
    return root


@pytest.fixture
def plain_copy(plain_dataset, tmp_path) -> Path:
    """A private, mutable copy of ``plain_dataset``."""
    dst = tmp_path / "copy"
    shutil.copytree(plain_dataset, dst)
    return dst
