"""``flowkit dataset merge``: per-task datasets into one multi-task dataset, and the per-task split."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.dataset import keys
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.merge import MergeConfig, merge_datasets
from flowkit.dataset.meta import read_dataset_meta, read_episode_metas, write_json_atomic
from flowkit.dataset.reader import episode_arrays, episode_bounds, load_dataset
from flowkit.dataset.validate import validate
from flowkit.dataset.writer import write_dataset
from flowkit.errors import ConfigError, InputError
from flowkit.train.data import FrameTable, load_frame_table, split_episodes
from flowkit.train.evaluation import episode_tasks, find_recording
from tests.dataset.conftest import REPO_ID, TEST_CFG
from tests.dataset.synthetic import make_episode

TASK_A = "Grasp the tissue flap and lift it."
TASK_B = "Pick up the suture needle."


def _write(root: Path, names: list[str], task: str, cfg: DatasetWriterConfig = TEST_CFG) -> Path:
    eps = [make_episode(n, seed=i + 3 * len(task), task=task, T=6 + i) for i, n in enumerate(names)]
    write_dataset(root, REPO_ID, eps, cfg)
    return root


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def _merge_cli(*args: str):
    return CliRunner().invoke(app, ["dataset", "merge", *args])


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> tuple[Path, Path]:
    """Two single-task datasets: 3 episodes of TASK_A (6-8 frames) in one commit (one video file), 4 of
    TASK_B (6-9 frames) in two commits (two video files; flowkit extract writes one per episode)."""
    base = tmp_path_factory.mktemp("merge")
    one_commit = DatasetWriterConfig(parallel_encoding=False, commit_every=100)
    two_commits = DatasetWriterConfig(parallel_encoding=False, commit_every=2)
    return (_write(base / "ds-a", [f"single_reveal_{i}" for i in range(3)], TASK_A, one_commit),
            _write(base / "ds-b", [f"needle_pickup_{i}" for i in range(4)], TASK_B, two_commits))


@pytest.fixture(scope="module")
def merged(sources, tmp_path_factory) -> Path:
    a, b = sources
    before = {a: _snapshot(a), b: _snapshot(b)}
    out = tmp_path_factory.mktemp("merged") / "ds-multi"
    res = _merge_cli(str(a), str(b), "--out", str(out))  # flowkit dataset merge, end to end
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "episodes 0..2 (21 frames" in text and "episodes 3..6 (30 frames" in text
    assert "7 episodes, 51 frames, 2 task(s)" in text
    assert before == {a: _snapshot(a), b: _snapshot(b)}  # inputs are only read
    return out


def test_merged_dataset_loads_with_every_frame_and_both_tasks(sources, merged):
    a, b = sources
    ds = load_dataset(merged, video_backend="pyav")
    src = [load_dataset(a, video_backend="pyav"), load_dataset(b, video_backend="pyav")]
    assert ds.meta.total_episodes == 7 and len(ds) == (6 + 7 + 8) + (6 + 7 + 8 + 9)
    assert set(ds.meta.tasks.index) == {TASK_A, TASK_B}
    for new, (s, old) in enumerate([(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (1, 3)]):
        got = episode_arrays(ds, new, [keys.CONTACT_FLOW, keys.POINTCLOUD, keys.QUERIES])
        want = episode_arrays(src[s], old, [keys.CONTACT_FLOW, keys.POINTCLOUD, keys.QUERIES])
        assert all(np.array_equal(got[k], want[k]) for k in want)
    # The videos are LeRobot's concatenation: a frame of the second input decodes as in its own dataset.
    for new, s, old in ((3, 1, 0), (6, 1, 3), (2, 0, 2)):
        start, stop = episode_bounds(ds, new)
        s_start, _ = episode_bounds(src[s], old)
        for offset in (0, stop - start - 1):
            item, ref = ds[start + offset], src[s][s_start + offset]
            assert item["task"] == ref["task"] == (TASK_A if s == 0 else TASK_B)
            for key in keys.IMAGE_KEYS:
                assert torch.equal(item[key], ref[key])


def test_flowkit_metadata_maps_every_merged_episode_to_its_task_and_recording(sources, merged, tmp_path):
    metas = read_episode_metas(merged)
    assert sorted(metas) == list(range(7))
    want = [(f"single_reveal_{i}", TASK_A, 0, i) for i in range(3)] + [
        (f"needle_pickup_{i}", TASK_B, 1, i) for i in range(4)]
    for index, (source, task, s, old) in enumerate(want):
        m = metas[index]
        assert (m["episode_index"], m["source"], m["task"]) == (index, source, task)
        assert m["merged_from"] == {"dataset": str(sources[s]), "episode_index": old}
        original = read_episode_metas(sources[s])[old]
        assert {k: v for k, v in m.items() if k not in ("episode_index", "merged_from")} == {
            k: v for k, v in original.items() if k != "episode_index"}
    ds_meta = read_dataset_meta(merged)
    assert [(p["episodes"], p["tasks"]) for p in ds_meta["merged_from"]] == [([0, 3], [TASK_A]), ([3, 7], [TASK_B])]
    # What flowkit train --eval-only reads: the task of each episode, and its recording by source name.
    assert episode_tasks(merged, np.arange(7)) == {i: w[1] for i, w in enumerate(want)}
    for source, *_ in want:
        (tmp_path / "videos" / source.rsplit("_", 1)[0] / source / "gt").mkdir(parents=True, exist_ok=True)
    for index, (source, *_) in enumerate(want):
        assert find_recording(tmp_path / "videos", metas[index]["source"]).name == source


def test_flowkit_validate_accepts_the_merged_dataset(merged):
    report = validate(merged, video_backend="pyav")
    assert report.ok, report.render()
    res = CliRunner().invoke(app, ["validate", str(merged), "--no-decode"])
    assert res.exit_code == 0, res.output


def test_per_task_split_of_the_merged_dataset_equals_each_sources_split(sources, merged):
    tables = {root: load_frame_table(root) for root in (*sources, merged)}
    metas = {root: read_episode_metas(root) for root in tables}

    def held_out(root: Path, val_fraction: float, seed: int) -> set[str]:
        split = split_episodes(tables[root], val_fraction, seed)
        return {metas[root][e]["source"] for e in split.val_episodes}

    for val_fraction, seed in [(0.34, 0), (0.34, 7), (0.5, 1), (0.25, 3), (0.2, 11)]:
        per_task = held_out(sources[0], val_fraction, seed) | held_out(sources[1], val_fraction, seed)
        assert held_out(merged, val_fraction, seed) == per_task
        assert any(s.startswith("single") for s in per_task) and any(s.startswith("needle") for s in per_task)


def _table(root: Path, tasks: list[str | None], frames: int = 2) -> FrameTable:
    """A FrameTable of len(tasks) episodes whose meta/flowkit files give each episode's task (None: no file)."""
    for e, task in enumerate(tasks):
        if task is not None:
            write_json_atomic(root / "meta" / "flowkit" / f"episode_{e:06d}.json", {"episode_index": e, "task": task})
    F, E = frames * len(tasks), len(tasks)
    return FrameTable(
        cloud=np.zeros((F, 1, 3), np.float32), count=np.ones(F, np.int64), queries=np.zeros((F, 1, 3), np.float32),
        visibility=np.ones((F, 1), np.float32), target=np.zeros((F, 1, 1, 4), np.float32),
        valid=np.ones((F, 1, 1), np.float32), episode=np.repeat(np.arange(E), frames),
        prev_row=np.arange(F), fps=10.0, root=root,
    )


def _old_split(num_episodes: int, val_fraction: float, seed: int) -> tuple[int, ...]:
    """split_episodes' held-out episodes before the per-task split: one draw over all episodes."""
    eps = np.arange(num_episodes)
    perm = np.random.default_rng(seed).permutation(eps)
    n_val = 0
    if val_fraction > 0 and num_episodes >= 2:
        n_val = min(num_episodes - 1, max(1, round(val_fraction * num_episodes)))
    return tuple(int(e) for e in np.sort(perm[:n_val]))


@pytest.mark.parametrize("with_meta", [True, False])
def test_single_task_split_is_unchanged(tmp_path, with_meta):
    for E in (1, 2, 5, 20, 37):
        root = tmp_path / f"E{E}"
        table = _table(root, ["one task" if with_meta else None] * E)
        for seed in (0, 1, 42):
            for fraction in (0.0, 0.1, 0.2, 0.5):
                split = split_episodes(table, fraction, seed)
                assert split.val_episodes == _old_split(E, fraction, seed), (E, seed, fraction)
                assert set(split.train_episodes) == set(range(E)) - set(split.val_episodes)


def test_multi_task_split_draws_each_task_like_its_own_dataset(tmp_path):
    tasks = ["a"] * 10 + ["b"] * 6 + ["c"] * 3
    split = split_episodes(_table(tmp_path, tasks), 0.2, seed=5)
    assert split.val_episodes == (*_old_split(10, 0.2, 5), *(10 + e for e in _old_split(6, 0.2, 5)),
                                  *(16 + e for e in _old_split(3, 0.2, 5)))
    # the old single draw over all 19 episodes would hold out a different set
    assert split.val_episodes != _old_split(19, 0.2, 5)


@pytest.mark.parametrize(("field", "kw"), [("K", {"K": 6}), ("H", {"H": 3}), ("n_arms", {"with_actions": True})])
def test_mismatched_features_exit_2_naming_the_field_and_write_nothing(sources, tmp_path, field, kw):
    cfg = TEST_CFG if "with_actions" not in kw else DatasetWriterConfig(parallel_encoding=False, include_actions=True)
    other = tmp_path / "ds-other"
    write_dataset(other, REPO_ID, [make_episode("other_0", seed=9, task="other", **kw)], cfg)
    out = tmp_path / "out" / "merged"
    res = _merge_cli(str(sources[0]), str(other), "--out", str(out))
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())
    assert f"{field} (" in text and "ds-other" in text and "meta/flowkit/dataset.json" in text
    assert not (tmp_path / "out").exists()  # checked before anything is created


def test_bad_inputs_are_refused_with_a_clear_message(sources, tmp_path):
    a, b = sources
    out = tmp_path / "merged"
    res = _merge_cli(str(a), "--out", str(out))
    assert res.exit_code == 2 and "at least two" in res.output
    res = _merge_cli(str(a), str(tmp_path / "nothing"), "--out", str(out))
    assert res.exit_code == 2 and "nothing" in res.output and "no such dataset folder" in res.output
    res = _merge_cli(str(a), str(a), "--out", str(out))
    assert res.exit_code == 2 and "same dataset" in res.output
    (tmp_path / "exists").mkdir()
    res = _merge_cli(str(a), str(b), "--out", str(tmp_path / "exists"))
    assert res.exit_code == 2 and "exists" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists"]
    shutil.copytree(a, tmp_path / "copy")  # the same recordings twice (true and extracted labels, say)
    with pytest.raises(InputError, match="recording 'single_reveal_0'"):
        merge_datasets(MergeConfig(inputs=(str(a), str(tmp_path / "copy")), out=str(out)))
    assert not out.exists()
    with pytest.raises(ConfigError, match="one of the inputs"):
        MergeConfig(inputs=(str(a), str(b)), out=str(b))


def test_a_failure_while_merging_leaves_no_output(sources, tmp_path, monkeypatch):
    from flowkit.dataset import merge

    def half_written(inputs, repo_id, staged, *sizes):
        (staged / "meta").mkdir(parents=True)
        (staged / "meta" / "info.json").write_text("{}")
        raise InputError("disk full")

    monkeypatch.setattr(merge, "_aggregate", half_written)
    with pytest.raises(InputError, match="disk full"):
        merge_datasets(MergeConfig(inputs=tuple(str(s) for s in sources), out=str(tmp_path / "merged")))
    assert list(tmp_path.iterdir()) == []  # neither the output nor the hidden work folder is left
