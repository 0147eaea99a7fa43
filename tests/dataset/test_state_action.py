"""LeRobot's conventional ``observation.state``/``action`` and ``robot_type``, from a recording's kinematics."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from flowkit.dataset import keys
from flowkit.dataset.checks import check_episode, include_actions_for
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import recording_robot_type
from flowkit.dataset.features import DatasetLayout
from flowkit.dataset.meta import read_episode_metas, read_layout
from flowkit.dataset.writer import write_dataset
from flowkit.errors import ConfigError, InputError
from tests.dataset.conftest import REPO_ID, TEST_CFG
from tests.dataset.synthetic import IMAGE_HW, make_episode


def _info(root) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def _episode_column(root, key: str, episode: int) -> np.ndarray:
    """(T, ...) values of feature ``key`` for one episode, read from the parquet files."""
    rows = []
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["episode_index", key])
        rows += [v for e, v in zip(table["episode_index"].to_pylist(), table[key].to_pylist()) if e == episode]
    return np.asarray(rows)


def test_kinematics_give_state_action_and_robot_type_by_default(kinematic_dataset):
    info = _info(kinematic_dataset)
    assert info["robot_type"] == "dvrk"
    names = [f"arm{a}.{n}" for a in (0, 1) for n in ("x", "y", "z", "qx", "qy", "qz", "qw", "jaw")]
    for key in (keys.STATE, keys.ACTION):
        assert info["features"][key]["shape"] == [16]
        assert info["features"][key]["names"] == names
    assert read_layout(kinematic_dataset).n_arms == 2
    assert all(m["has_actions"] and m["robot_type"] == "dvrk" for m in read_episode_metas(kinematic_dataset).values())

    state = _episode_column(kinematic_dataset, keys.STATE, 0)  # (T, 16)
    action = _episode_column(kinematic_dataset, keys.ACTION, 0)
    T = len(state)
    assert T == 8
    # make_episode: identity orientation, x = 0.01 t (world), jaw 0.5 -> 0, origin_world_m (0.1, -0.2, 0.3)
    expected_arm = np.column_stack([
        0.01 * np.arange(T) - 0.1, np.full(T, 0.2), np.full(T, -0.3),
        np.zeros((T, 3)), np.ones(T), np.linspace(0.5, 0.0, T),
    ])
    np.testing.assert_allclose(state, np.tile(expected_arm, 2), atol=1e-6)
    np.testing.assert_array_equal(action[:-1], state[1:])  # action = the next frame's state
    np.testing.assert_array_equal(action[-1], state[-1])


def test_no_kinematics_no_state_and_robot_type_none(plain_dataset):
    info = _info(plain_dataset)
    assert info["robot_type"] is None
    assert keys.STATE not in info["features"] and keys.ACTION not in info["features"]
    assert read_layout(plain_dataset).n_arms is None


def test_a_dataset_without_state_keeps_its_features_when_kinematic_episodes_join(plain_copy):
    result = write_dataset(plain_copy, REPO_ID, [make_episode("rec_c", seed=2, with_actions=True, robot_type="dvrk")],
                           TEST_CFG)
    assert result.written == ("rec_c",)
    assert keys.STATE not in _info(plain_copy)["features"]
    meta = read_episode_metas(plain_copy)[2]
    assert meta["has_actions"] is False and meta["robot_type"] == "dvrk"


def test_include_actions_resolution():
    kin, bare = make_episode("kin", with_actions=True), make_episode("bare")
    with_state = DatasetLayout(K=8, N=32, H=4, n_tools=2, image_hw=IMAGE_HW, n_arms=2)
    without = DatasetLayout(K=8, N=32, H=4, n_tools=2, image_hw=IMAGE_HW)
    assert include_actions_for(kin, None, None) is True
    assert include_actions_for(kin, None, with_state) is True
    assert include_actions_for(kin, None, without) is False  # an existing dataset keeps its features
    assert include_actions_for(bare, None, None) is False
    assert include_actions_for(kin, False, None) is False
    with pytest.raises(InputError, match=r"'bare': include_actions is set but the recording has no kinematics"):
        check_episode(bare, image_hw=IMAGE_HW, include_actions=True)
    layout, _ = check_episode(kin, image_hw=IMAGE_HW, include_actions=None)
    assert layout.n_arms == 2
    # a kinematics-free episode cannot join a dataset that has state/action
    with pytest.raises(InputError, match=r"'bare': action arms is None but the dataset's other episodes have 2"):
        check_episode(bare, image_hw=IMAGE_HW, include_actions=None, dataset=(with_state, 10))


def test_robot_type_from_meta_and_config_checks():
    assert recording_robot_type({"robot": "lapsurgie", "task": "x"}) == "lapsurgie"
    assert recording_robot_type({"robot_type": "dvrk"}) == "dvrk"
    assert recording_robot_type({"robot": ""}) is None and recording_robot_type({}) is None
    with pytest.raises(ConfigError, match=r"include_actions must be true, false or null.*'yes'"):
        DatasetWriterConfig(include_actions="yes")
    with pytest.raises(ConfigError, match=r"robot_type must be a robot name"):
        DatasetWriterConfig(robot_type="")
    with pytest.raises(InputError, match=r"robot_type must be a robot name or None"):
        make_episode("x", robot_type=3)
