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


def test_datasets_without_the_new_features_load_with_the_old_behaviour(synth_ds):
    # flowkit.train.synthetic writes no query_known / contact_flow_contact_valid: every query is known and
    # contact is supervised exactly where the displacement is.
    table = load_frame_table(synth_ds)
    assert table.known is None and table.contact_valid is None
    b = table.batch(np.arange(4))
    assert torch.equal(b.contact_valid, b.valid) and torch.equal(b.query_known, torch.ones_like(b.visibility))
    assert b.real_now.all() and b.real_prev.all()  # synthetic clouds have count == N


def test_batch_marks_real_rows_from_the_counts_and_reads_the_new_features(tmp_path):
    from flowkit.dataset.config import DatasetWriterConfig
    from flowkit.dataset.writer import write_dataset
    from tests.dataset.synthetic import make_episode

    ep = make_episode("rec_a", seed=0)
    root = tmp_path / "ds"
    write_dataset(root, "flowkit/t", [ep], DatasetWriterConfig(parallel_encoding=False))
    table = load_frame_table(root)
    assert table.known is not None and table.contact_valid is not None
    b = table.batch(np.array([0, 3]))
    count = np.asarray(ep.count)
    n = table.cloud.shape[1]
    np.testing.assert_array_equal(b.real_now.numpy(), np.arange(n)[None] < count[[0, 3], None])
    np.testing.assert_array_equal(b.real_prev.numpy(), np.arange(n)[None] < count[[0, 2], None])
    # query 0 is uncovered at the last 2 frames: displacement invalid, contact still supervised
    last = table.batch(np.array([len(table) - 3]))
    assert last.valid[0, 0, 0] == 0 and last.contact_valid[0, 0, 0] == 1 and last.query_known[0, 0] == 1


def test_patch_masking_marks_refilled_rows_as_not_real(synth_ds):
    from flowkit.train import AugmentConfig
    from flowkit.train.trainer import augment_batch

    table = load_frame_table(synth_ds)
    cfg = tiny_train_config(synth_ds, synth_ds.parent / "unused",
                            augment=AugmentConfig(rotation="none", num_patches=8, mask_ratio=0.5, mask_prob=1.0))
    b = augment_batch(table.batch(np.arange(4)), cfg, torch.Generator().manual_seed(0))
    removed = (~b.real_now).sum(dim=1)
    assert (removed > 0).all() and (removed < b.real_now.shape[1]).all()
    # a kept row is still where it was; a removed one is a copy of a kept row
    orig = table.batch(np.arange(4))
    assert torch.equal(b.cloud_now[b.real_now], orig.cloud_now[b.real_now])
