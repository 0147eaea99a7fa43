"""Resumption and crash safety: only new episodes are added, and a SIGKILL never breaks the dataset."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flowkit.dataset import keys
from flowkit.dataset.episode import LazyEpisode
from flowkit.dataset.reader import episode_arrays, load_dataset
from flowkit.dataset.writer import (
    COMPLETE_MARKER,
    previous_path,
    recover,
    staging_path,
    write_dataset,
    written_sources,
)
from flowkit.errors import LockError
from tests.dataset import kill_child
from tests.dataset.conftest import REPO_ID, TEST_CFG
from tests.dataset.synthetic import make_episode


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in root.rglob("*")
        if p.is_file()
    }


def _must_not_load(name: str):
    def load():
        raise AssertionError(f"{name} is already in the dataset and must not be extracted again")

    return load


def test_resume_adds_only_new_episodes(plain_copy):
    before = _hashes(plain_copy)
    sources = [
        LazyEpisode("rec_a", _must_not_load("rec_a")),
        LazyEpisode("rec_b", _must_not_load("rec_b")),
        make_episode("rec_c", seed=2),
    ]
    result = write_dataset(plain_copy, REPO_ID, sources, TEST_CFG)
    assert result.written == ("rec_c",) and result.skipped == ("rec_a", "rec_b") and result.num_episodes == 3
    # only the new episode's frames count towards the write figures (8 frames each)
    assert result.frames_written == 8 and result.seconds > 0 and result.frames_per_s == 8 / result.seconds
    assert written_sources(plain_copy) == {"rec_a": 0, "rec_b": 1, "rec_c": 2}
    ds = load_dataset(plain_copy)
    assert ds.num_episodes == 3 and len(ds) == 24
    assert episode_arrays(ds, 2, ["index"])["index"].tolist() == list(range(16, 24))
    # the episodes written before are byte-identical (hard-linked data/videos were not rewritten)
    after = _hashes(plain_copy)
    for rel, digest in before.items():
        if rel.startswith(("data/", "videos/")):
            assert after[rel] == digest, rel
    again = write_dataset(plain_copy, REPO_ID, [make_episode("rec_c", seed=2)], TEST_CFG)
    assert again.written == () and again.skipped == ("rec_c",)
    assert again.frames_written == 0 and again.frames_per_s == 0.0


def test_recover_every_interrupted_swap_state(plain_dataset, tmp_path):
    root = tmp_path / "ds"
    staging, previous = staging_path(root), previous_path(root)

    # killed while writing into staging: drop staging, keep root
    shutil.copytree(plain_dataset, root)
    shutil.copytree(plain_dataset, staging)
    recover(root)
    assert root.is_dir() and not staging.exists()

    # killed between the two renames, staging complete: move staging in
    os.rename(root, previous)
    shutil.copytree(plain_dataset, staging)
    (staging / "new_marker").write_text("staged")
    (staging / COMPLETE_MARKER).write_text("complete\n")
    recover(root)
    assert (root / "new_marker").is_file() and not previous.exists() and not staging.exists()
    assert not (root / COMPLETE_MARKER).exists()

    # killed between the renames with an incomplete staging: put the previous dataset back
    (root / "old_marker").write_text("previous")
    os.rename(root, previous)
    shutil.copytree(plain_dataset, staging)
    recover(root)
    assert (root / "old_marker").is_file() and not previous.exists() and not staging.exists()

    # killed after the swap, before removing the previous copy
    shutil.copytree(plain_dataset, previous)
    recover(root)
    assert root.is_dir() and not previous.exists()
    assert load_dataset(root).num_episodes == 2


def test_second_writer_is_locked_out(tmp_path):
    import fcntl

    root = tmp_path / "ds"
    with open(tmp_path / "ds.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(LockError, match="another flowkit process"):
            write_dataset(root, REPO_ID, [make_episode("a")], TEST_CFG)


def _run_child(root: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, kill_child.__file__, str(root), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def test_sigkill_mid_write_then_rerun_equals_clean_run(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    marker = tmp_path / "marker"
    child = _run_child(killed, "--hang-after-frames", "4", "--marker", str(marker))
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert child.poll() is None, child.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline, "child never reached rec_1"
        time.sleep(0.1)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL

    # right after the kill the dataset is the last commit: rec_0 only, loadable by LeRobot
    assert staging_path(killed).is_dir()  # the unfinished commit of rec_1
    ds = load_dataset(killed)
    assert ds.num_episodes == 1 and written_sources(killed) == {"rec_0": 0}
    ds[len(ds) - 1]  # decodes

    rerun = write_dataset(killed, REPO_ID, kill_child.episodes(None, None), TEST_CFG)
    assert rerun.written == ("rec_1", "rec_2") and rerun.skipped == ("rec_0",)
    assert not staging_path(killed).exists()
    write_dataset(clean, REPO_ID, kill_child.episodes(None, None), TEST_CFG)

    a, b = load_dataset(killed), load_dataset(clean)
    assert (a.num_episodes, len(a)) == (b.num_episodes, len(b)) == (3, 24)
    assert written_sources(killed) == written_sources(clean)
    for ep in range(3):
        xa, xb = episode_arrays(a, ep, None), episode_arrays(b, ep, None)
        assert set(xa) == set(xb)
        for key in xa:
            np.testing.assert_array_equal(xa[key], xb[key], err_msg=f"episode {ep} {key}")
    for i in range(len(a)):
        ia, ib = a[i], b[i]
        for key in keys.IMAGE_KEYS:
            diff = (ia[key] - ib[key]).abs().max().item()
            assert diff < 2 / 255, f"frame {i} {key} differs by {diff}"


@pytest.mark.parametrize("interval_s, commits", [(None, 1), (1e-9, 3)])
def test_commit_interval_bounds_the_work_a_crash_can_lose(tmp_path, monkeypatch, interval_s, commits):
    from dataclasses import replace

    from flowkit.dataset import writer

    calls = []
    real_commit = writer._StagedSession.commit
    monkeypatch.setattr(writer._StagedSession, "commit", lambda self: (calls.append(self.num_added), real_commit(self)))
    cfg = replace(TEST_CFG, commit_every=100, commit_interval_s=interval_s)
    result = write_dataset(tmp_path / "ds", REPO_ID, [make_episode(f"rec_{i}", seed=i) for i in range(3)], cfg)
    assert result.num_episodes == 3 and len(calls) == commits and sum(calls) == 3
    assert load_dataset(tmp_path / "ds").num_episodes == 3
