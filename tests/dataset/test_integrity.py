"""Integrity (issue 12): no lost frame reported as success, no deleted dataset, reads that create nothing."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from flowkit.dataset import keys
from flowkit.dataset.backend import hf_datasets_cache_dir
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import LazyEpisode
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.dataset.summary import summarize
from flowkit.dataset.writer import (
    check_output_root,
    previous_path,
    recover,
    verify_episode_frames,
    write_dataset,
    written_sources,
)
from flowkit.errors import InputError
from tests.dataset.conftest import REPO_ID
from tests.dataset.synthetic import make_episode

STREAMING = DatasetWriterConfig(parallel_encoding=False, streaming_encoding=True)


def _lazy(name: str, seed: int, **kw) -> LazyEpisode:
    return LazyEpisode(name, loader=lambda: make_episode(name, seed=seed, **kw))


def _drop_one_left_frame(monkeypatch, *, times: int = 1) -> list[int]:
    """Make LeRobot's streaming encoder lose the 3rd left frame of the next ``times`` episodes, as its
    queue-full path does (the frame never reaches the encoder, nothing is raised)."""
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    original = StreamingVideoEncoder.feed_frame
    calls = {"left": 0}
    dropped: list[int] = []

    def feed_frame(self, video_key, image):
        if video_key == keys.IMAGE_LEFT:
            calls["left"] += 1
            if calls["left"] % 8 == 3 and len(dropped) < times:
                dropped.append(calls["left"])
                return None
        return original(self, video_key, image)

    monkeypatch.setattr(StreamingVideoEncoder, "feed_frame", feed_frame)
    return dropped


def _video_frames(root: Path, key: str) -> int:
    import av

    (path,) = sorted((root / "videos" / key).glob("*/*.mp4"))
    with av.open(str(path)) as c:
        return sum(1 for p in c.demux(c.streams.video[0]) if p.size > 0)


def test_verify_counts_a_clean_dataset_as_exact(plain_dataset):
    assert verify_episode_frames(plain_dataset, {0: ("rec_a", 8), 1: ("rec_b", 8)}) == []
    problems = verify_episode_frames(plain_dataset, {1: ("rec_b", 9)})
    assert any("rec_b" in p and "expected 9" in p for p in problems)


def test_dropped_frame_is_reencoded_not_reported_ok(tmp_path, monkeypatch):
    dropped = _drop_one_left_frame(monkeypatch)
    root = tmp_path / "ds"
    result = write_dataset(root, REPO_ID, [_lazy("rec_a", 0), _lazy("rec_b", 1)],
                           DatasetWriterConfig(parallel_encoding=False, commit_every=2))
    assert dropped == [3]  # the encoder really lost a frame of rec_a
    assert result.reencoded == ("rec_a", "rec_b") and result.written == ("rec_a", "rec_b")
    assert _video_frames(root, keys.IMAGE_LEFT) == 16 and _video_frames(root, keys.IMAGE_RIGHT) == 16
    assert verify_episode_frames(root, {0: ("rec_a", 8), 1: ("rec_b", 8)}) == []
    assert not (tmp_path / "ds.staging").exists()


def test_dropped_frame_of_a_checked_extraction_source_is_reencoded(tmp_path, monkeypatch):
    # flowkit extract hands the writer each episode already loaded once (checked before LeRobot): the
    # re-encoding after a lost frame must load it afresh, not reuse its consumed frame stream.
    from flowkit.dataset.from_cache import reloadable

    dropped = _drop_one_left_frame(monkeypatch)
    root = tmp_path / "ds"
    sources = [reloadable(make_episode(n, seed=i), _lazy(n, i)) for i, n in enumerate(("rec_a", "rec_b"))]
    result = write_dataset(root, REPO_ID, sources, DatasetWriterConfig(parallel_encoding=False, commit_every=2))
    assert dropped == [3]
    assert result.reencoded == ("rec_a", "rec_b") and result.written == ("rec_a", "rec_b")
    assert verify_episode_frames(root, {0: ("rec_a", 8), 1: ("rec_b", 8)}) == []


def test_dropped_frame_of_unreloadable_episode_fails_it_and_keeps_earlier_commits(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    write_dataset(root, REPO_ID, [make_episode("rec_a", seed=0)], STREAMING)
    _drop_one_left_frame(monkeypatch)
    with pytest.raises(InputError, match=r"rec_b.*not written.*observation.images.left holds 7 frames, expected 8"):
        write_dataset(root, REPO_ID, [make_episode("rec_b", seed=1)], STREAMING)
    assert written_sources(root) == {"rec_a": 0}
    assert _video_frames(root, keys.IMAGE_LEFT) == 8


def test_empty_dataset_beside_previous_never_deletes_the_previous(plain_dataset, tmp_path):
    # flowkit extract A --out ds; mv ds ds.previous; mkdir ds; flowkit extract B --out ds
    root = tmp_path / "ds"
    shutil.copytree(plain_dataset, previous_path(root))
    (root / "meta").mkdir(parents=True)  # what a LeRobot load of the missing dataset leaves
    result = write_dataset(root, REPO_ID, [make_episode("rec_c", seed=2)],
                           DatasetWriterConfig(parallel_encoding=False))
    assert result.written == ("rec_c",)
    assert written_sources(root) == {"rec_a": 0, "rec_b": 1, "rec_c": 2}
    assert not previous_path(root).exists()


def test_foreign_dataset_beside_previous_is_kept_and_refused(plain_dataset, tmp_path):
    root = tmp_path / "ds"
    write_dataset(tmp_path / "other", REPO_ID, [make_episode("other", seed=3)],
                  DatasetWriterConfig(parallel_encoding=False))
    os.rename(tmp_path / "other", root)
    shutil.copytree(plain_dataset, previous_path(root))
    with pytest.raises(InputError, match="flowkit deletes neither"):
        recover(root)
    assert written_sources(previous_path(root)) == {"rec_a": 0, "rec_b": 1}
    assert written_sources(root) == {"other": 0}


def test_existing_empty_out_folder_is_writable(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    result = write_dataset(root, REPO_ID, [make_episode("rec_a", seed=0)], DatasetWriterConfig(parallel_encoding=False))
    assert result.num_episodes == 1 and load_dataset(root).num_episodes == 1


def test_out_folder_with_other_files_is_refused_before_any_work(tmp_path):
    root = tmp_path / "notes"
    root.mkdir()
    (root / "todo.txt").write_text("keep me")
    with pytest.raises(InputError, match=r"holds files but no LeRobot dataset"):
        check_output_root(root)
    with pytest.raises(InputError, match=r"holds files but no LeRobot dataset"):
        write_dataset(root, REPO_ID, [make_episode("rec_a", seed=0)])
    assert sorted(p.name for p in root.iterdir()) == ["todo.txt"]


@pytest.mark.parametrize("reader", [summarize, load_dataset])
def test_reading_a_missing_path_creates_nothing(tmp_path, reader):
    missing = tmp_path / "nope"
    with pytest.raises(InputError, match="no such dataset folder"):
        reader(missing)
    assert not missing.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"meta/info.json.*missing"):
        reader(empty)
    assert list(empty.iterdir()) == []


def test_loads_keep_the_hf_datasets_cache_out_of_home(plain_dataset, tmp_path, monkeypatch):
    import datasets.config

    home_cache = tmp_path / "home_cache"
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", str(home_cache))
    ds = load_dataset(plain_dataset)
    assert not home_cache.exists() or not any(home_cache.rglob("*"))
    cache_files = [Path(f["filename"]) for f in ds.hf_dataset.cache_files]
    assert cache_files and all(hf_datasets_cache_dir() in f.parents for f in cache_files)
    assert datasets.config.HF_DATASETS_CACHE == str(home_cache)  # restored after the load
    assert episode_arrays(ds, 0, [keys.CONTACT])[keys.CONTACT].shape == (8, 8)


def test_summary_counts_real_queries_only(tmp_path):
    from flowkit.dataset.episode import pad_queries

    root = tmp_path / "ds"
    # 8 real queries (query 0 lost at the end), padded to K=32: 1 of 8 real lost, not 25 of 32
    write_dataset(root, REPO_ID, [pad_queries(make_episode("rec_a", seed=0), 32)],
                  DatasetWriterConfig(parallel_encoding=False))
    ep = summarize(root).episodes[0]
    assert ep.queries == 8
    assert ep.queries_lost == 1 / 8
    assert ep.mean_visibility == 61 / 64
    assert np.isclose(ep.valid_target_fraction, (154 + 14) / (8 * 8 * 4))
