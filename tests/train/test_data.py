"""Reading contact-flow datasets: agreement with LeRobotDataset, splits, statistics and clear errors."""

import numpy as np
import pytest
import torch
from conftest import tiny_train_config

from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.model import Normalization
from flowkit.train import train
from flowkit.train.data import load_frame_table, open_lerobot, split_episodes
from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset


def test_frame_table_matches_lerobot_getitem_with_delta_timestamps(synth_ds):
    table = load_frame_table(synth_ds)
    ds = open_lerobot(synth_ds)
    assert len(table) == len(ds) == 64
    for idx in (0, 1, 15, 16, 17, 40):
        item = ds[idx]
        b = table.batch(np.array([idx]))
        assert torch.equal(b.cloud_prev[0], item[keys.POINTCLOUD][0])
        assert torch.equal(b.cloud_now[0], item[keys.POINTCLOUD][1])
        assert torch.equal(b.queries[0], item[keys.QUERIES])
        assert torch.equal(b.target[0], item[keys.CONTACT_FLOW])
        assert torch.equal(b.valid[0], item[keys.CONTACT_FLOW_VALID])
    # episode starts repeat their first frame as P_{t-1}
    assert table.prev_row[16] == 16 and table.prev_row[17] == 16


def test_split_is_episode_level_and_seeded(synth_ds):
    table = load_frame_table(synth_ds)
    s = split_episodes(table, 0.25, seed=0)
    assert len(s.val_episodes) == 1 and len(s.train_episodes) == 3
    assert set(table.episode[s.train_rows]).isdisjoint(set(table.episode[s.val_rows]))
    assert len(s.train_rows) + len(s.val_rows) == len(table)
    again = split_episodes(table, 0.25, seed=0)
    assert again.val_episodes == s.val_episodes and np.array_equal(again.val_rows, s.val_rows)
    assert split_episodes(table, 0.0, seed=0).val_rows.size == 0


def test_normalization_uses_valid_targets_only():
    target = np.zeros((2, 1, 2, 4), np.float32)
    target[0, 0, 0] = [0.001, 0.002, 0.003, 1.0]
    target[0, 0, 1] = [0.003, 0.002, 0.001, 0.0]
    target[1] = 1e6  # invalid: must not move the statistics
    valid = np.array([[[1, 1]], [[0, 0]]], np.float32)
    n = Normalization.from_targets(target, valid)
    assert np.allclose(n.mean, [0.002, 0.002, 0.002, 0.5])
    assert np.allclose(n.std, [0.001, 1.0, 0.001, 0.5])  # constant dy channel falls back to std 1
    assert n.count == 2
    with pytest.raises(InputError, match="no valid contact-flow targets"):
        Normalization.from_targets(target, np.zeros_like(valid))


def test_image_features_are_never_decoded(tmp_path):
    root = make_synthetic_dataset(tmp_path / "img", SyntheticConfig(episodes=2, frames=4, with_images=True))
    table = load_frame_table(root)
    assert len(table) == 8 and table.cloud.shape == (8, 64, 3)


def test_missing_features_name_the_file_and_feature(tmp_path):
    root = make_synthetic_dataset(tmp_path / "bad", SyntheticConfig(episodes=1, frames=3), drop_features=(keys.CONTACT_FLOW_VALID,))
    with pytest.raises(InputError, match=r"info\.json: features \['contact_flow_valid'\] missing"):
        load_frame_table(root)
    with pytest.raises(InputError, match="not a LeRobot dataset"):
        load_frame_table(tmp_path / "nowhere")


def test_horizon_mismatch_is_a_config_error(synth_ds, tmp_path):
    from flowkit.train.synthetic import tiny_model_config

    cfg = tiny_train_config(synth_ds, tmp_path, model=tiny_model_config(horizon=6))
    with pytest.raises(ConfigError, match="set model.horizon: 4"):
        train(cfg)
    assert not (tmp_path / "run").exists()  # nothing written for a bad config
