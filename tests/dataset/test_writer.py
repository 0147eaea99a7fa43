"""Round trip through LeRobot: what the writer stores is what LeRobotDataset gives back."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from flowkit.dataset import keys
from flowkit.dataset.backend import probe_video_backend
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import pad_queries
from flowkit.dataset.meta import episode_meta_path, read_dataset_meta
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.dataset.writer import episode_frame_arrays, write_dataset
from flowkit.errors import ConfigError, InputError
from tests.dataset.conftest import REPO_ID, TEST_CFG
from tests.dataset.synthetic import FPS, IMAGE_HW, make_episode, stereo_frames


def _lerobot(root, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(REPO_ID, root=root, video_backend=probe_video_backend(), **kw)


def test_round_trip_arrays_equal(action_dataset):
    ds = _lerobot(action_dataset)
    assert ds.num_episodes == 2 and len(ds) == 16 and ds.fps == FPS
    for index, (name, seed) in enumerate([("rec_a", 0), ("rec_b", 1)]):
        expected = episode_frame_arrays(
            make_episode(name, seed=seed, with_actions=True), include_actions=True
        )
        got = episode_arrays(ds, index, list(expected))
        for key, value in expected.items():
            stored = got[key].reshape(value.shape)
            np.testing.assert_array_equal(stored, value, err_msg=key)
        # never NaN in the dataset; query 0, uncovered at the last 2 frames, is held at its last covered
        # position (frame T-3), invisible but known
        src = make_episode(name, seed=seed, with_actions=True)
        assert np.isfinite(got[keys.QUERIES]).all()
        np.testing.assert_array_equal(got[keys.QUERIES][-1, 0], src.queries_smooth_m[-3, 0])
        assert got[keys.QUERY_VISIBILITY][-1, 0] == 0 and got[keys.QUERY_KNOWN][-1, 0] == 1
        assert got[keys.jaw_valid(1)].reshape(-1)[0] == 0 and (got[keys.jaw_midpoint(1)][0] == 0).all()


def test_round_trip_items_and_video_frames(action_dataset):
    ds = _lerobot(action_dataset)
    item = ds[8 + 3]  # episode 1 (rec_b), frame 3
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 3
    assert item["task"] == "suture"
    assert item[keys.CONTACT_FLOW].shape == (8, 4, 4)
    assert item[keys.POINTCLOUD].shape == (32, 3)
    frames = list(stereo_frames(8, seed=1))
    for key, side in ((keys.IMAGE_LEFT, 0), (keys.IMAGE_RIGHT, 1)):
        img = item[key]
        assert img.shape == (3, *IMAGE_HW) and img.dtype == torch.float32
        decoded = (img.permute(1, 2, 0).numpy() * 255).astype(np.float32)
        err = np.abs(decoded - frames[3][side].astype(np.float32)).mean()
        assert err < 8.0, f"{key}: mean abs error {err:.1f} after video round trip"
    # the video is not some other frame: frame 3 differs from frame 0 by far more than the codec error
    other = np.abs(frames[0][0].astype(np.float32) - frames[3][0].astype(np.float32)).mean()
    assert other > 2 * err


def test_actions_are_next_state(action_dataset):
    ds = _lerobot(action_dataset)
    arr = episode_arrays(ds, 0, [keys.STATE, keys.ACTION])
    state, action = arr[keys.STATE], arr[keys.ACTION]
    assert state.shape == (8, 16)
    np.testing.assert_array_equal(action[:-1], state[1:])
    np.testing.assert_array_equal(action[-1], state[-1])
    # arm 0 x in the object frame = world x (0.01 t) minus origin x (0.1); identity rotation -> qw = 1
    np.testing.assert_allclose(state[:, 0], np.arange(8) * 0.01 - 0.1, atol=1e-6)
    np.testing.assert_allclose(state[:, 6], 1.0, atol=1e-6)
    assert ds.meta.features[keys.STATE]["names"][:3] == ["arm0.x", "arm0.y", "arm0.z"]


def test_default_has_no_actions_and_flowkit_meta(plain_dataset):
    ds = _lerobot(plain_dataset)
    assert keys.STATE not in ds.meta.features and keys.ACTION not in ds.meta.features
    assert ds.meta.features[keys.IMAGE_LEFT]["dtype"] == "video"
    assert list(ds.meta.features[keys.IMAGE_LEFT]["shape"]) == [*IMAGE_HW, 3]
    assert ds.meta.features[keys.IMAGE_LEFT]["names"] == ["height", "width", "channels"]
    meta = read_dataset_meta(plain_dataset)
    assert (meta["K"], meta["N"], meta["H"], meta["n_tools"], meta["fps"]) == (8, 32, 4, 2, FPS)
    assert meta["vcodec"] == TEST_CFG.vcodec
    ep = json.loads(episode_meta_path(plain_dataset, 1).read_text())
    assert ep["source"] == "rec_b" and ep["episode_index"] == 1 and ep["num_frames"] == 8
    assert ep["origin_world_m"] == [0.1, -0.2, 0.3]
    assert ep["calibration"]["K_left"] == np.eye(3).tolist()
    assert ep["config"] == {"tracker": "lk", "H": 4}
    assert ep["quality"]["tracker_lost"] == 0 and ep["quality"]["contact_events"] == 2
    assert not (plain_dataset / "images").exists()


def test_delta_timestamps_on_pointcloud(plain_dataset):
    ds = _lerobot(plain_dataset, delta_timestamps={keys.POINTCLOUD: [-1 / FPS, 0.0]})
    clouds = episode_arrays(ds, 0, [keys.POINTCLOUD])[keys.POINTCLOUD]
    item = ds[5]
    assert item[keys.POINTCLOUD].shape == (2, 32, 3)
    np.testing.assert_array_equal(item[keys.POINTCLOUD][0].numpy(), clouds[4])
    np.testing.assert_array_equal(item[keys.POINTCLOUD][1].numpy(), clouds[5])
    first = ds[8]  # first frame of episode 1: the previous cloud is padding, not episode 0's last frame
    assert first[f"{keys.POINTCLOUD}_is_pad"].tolist() == [True, False]


def test_lerobot_dataset_viz_and_dataloader(plain_dataset, tmp_path):
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    ds = _lerobot(plain_dataset, episodes=[1])
    rrd = visualize_dataset(
        ds, episode_index=1, batch_size=4, num_workers=0, mode="local", save=True, output_dir=tmp_path
    )
    assert rrd is not None and rrd.is_file() and rrd.stat().st_size > 1000
    loader = torch.utils.data.DataLoader(_lerobot(plain_dataset), batch_size=4, num_workers=0)
    batches = list(loader)
    assert sum(len(b["index"]) for b in batches) == 16
    assert batches[0][keys.CONTACT_FLOW].shape == (4, 8, 4, 4)


def test_reader_loads_with_probed_backend(plain_dataset):
    ds = load_dataset(plain_dataset)
    assert ds.video_backend in ("pyav", "torchcodec")
    assert ds[0][keys.IMAGE_RIGHT].shape == (3, *IMAGE_HW)


def test_frame_count_mismatch_keeps_committed_episodes(tmp_path):
    root = tmp_path / "ds"
    good = make_episode("good", seed=0)
    short = replace(make_episode("short", seed=1), frames=stereo_frames(5, seed=1))  # 5 pairs, T=8 arrays
    cfg = DatasetWriterConfig(parallel_encoding=False, commit_every=2)
    with pytest.raises(InputError, match="'short'.*5 stereo pairs but the arrays have T=8"):
        write_dataset(root, REPO_ID, [good, short], cfg)
    ds = _lerobot(root)  # the episode finished before the failure was kept
    assert ds.num_episodes == 1 and len(ds) == 8
    assert not (tmp_path / "ds.staging").exists()


def test_incompatible_episode_rejected(plain_copy):
    with pytest.raises(InputError, match="layout"):  # more queries than the dataset: refused
        write_dataset(plain_copy, REPO_ID, [make_episode("wide", K=12, seed=3)], TEST_CFG)
    with pytest.raises(InputError, match="fps"):
        write_dataset(plain_copy, REPO_ID, [make_episode("fast", fps=30, seed=3)], TEST_CFG)
    assert _lerobot(plain_copy).num_episodes == 2


def test_fewer_queries_are_padded_as_never_covered(plain_copy):
    # a small frame-0 mask gives fewer queries than the dataset's K=8: the rest are padded, masked out
    narrow = make_episode("narrow", K=5, seed=3)
    write_dataset(plain_copy, REPO_ID, [narrow], TEST_CFG)
    ds = _lerobot(plain_copy)
    assert ds.num_episodes == 3
    got = episode_arrays(ds, 2, [keys.QUERY_VISIBILITY, keys.CONTACT, keys.CONTACT_FLOW_VALID, keys.QUERIES])
    expected = episode_frame_arrays(narrow)
    assert got[keys.QUERY_VISIBILITY].shape == (8, 8)
    np.testing.assert_array_equal(got[keys.QUERY_VISIBILITY][:, :5], expected[keys.QUERY_VISIBILITY])
    np.testing.assert_allclose(got[keys.QUERIES][:, :5], expected[keys.QUERIES], atol=1e-6)
    assert not got[keys.QUERY_VISIBILITY][:, 5:].any() and not got[keys.CONTACT_FLOW_VALID][:, 5:].any()
    assert (got[keys.CONTACT][:, 5:] == 0).all()
    with pytest.raises(InputError, match="5 queries but the dataset has K=4"):
        pad_queries(narrow, 4)


def test_bad_inputs_name_the_field():
    ep = make_episode("x")
    with pytest.raises(InputError, match="'x': contact must lie in"):
        replace(ep, contact=ep.contact + 2.0)
    with pytest.raises(InputError, match=r"EpisodeArrays.visibility has shape \(8, 3\), expected \(8, 8\)"):
        replace(ep, visibility=ep.visibility[:, :3])
    with pytest.raises(ConfigError, match="commit_every"):
        DatasetWriterConfig(commit_every=0)
    with pytest.raises(ConfigError, match="vcodec"):
        write_dataset("/nonexistent/never", REPO_ID, [], DatasetWriterConfig(vcodec="mpeg1"))


def test_png_then_encode_path_round_trip(tmp_path):
    root = tmp_path / "png"
    cfg = DatasetWriterConfig(parallel_encoding=False, streaming_encoding=False, vcodec="libsvtav1")
    write_dataset(root, REPO_ID, [make_episode("rec_a", seed=0)], cfg)
    ds = _lerobot(root)
    assert ds.meta.features[keys.IMAGE_LEFT]["info"]["video.codec"] == "av1"
    frames = list(stereo_frames(8, seed=0))
    for t in (0, 7):
        decoded = ds[t][keys.IMAGE_LEFT].permute(1, 2, 0).numpy() * 255
        assert np.abs(decoded - frames[t][0].astype(np.float32)).mean() < 8.0
