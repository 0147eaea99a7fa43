"""Checks run before any stage when a dataset is written: integer fps, and where the task string comes from."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from io_fixtures import make_frames

from flowkit.errors import InputError
from flowkit.io import discover_episodes, open_source
from flowkit.io.checks import TaskChoice, check_dataset_fps, resolve_task
from flowkit.io.writers import write_frame_dirs


def _frames_episode(folder: Path, fps_text: str | None = "30"):
    write_frame_dirs(folder, make_frames(2, width=16, height=12), make_frames(2, side="right", width=16, height=12))
    if fps_text is not None:
        (folder / "fps.txt").write_text(fps_text)
    [spec] = discover_episodes(folder)
    return open_source(spec)


def test_non_integer_fps_is_refused_naming_the_file(tmp_path: Path) -> None:
    assert check_dataset_fps(_frames_episode(tmp_path / "ok")) == 30
    assert check_dataset_fps(_frames_episode(tmp_path / "near", "30.004")) == 30  # rounding of estimated rates
    src = _frames_episode(tmp_path / "ntsc", "29.97")
    with pytest.raises(InputError, match=r"ntsc/fps\.txt: frame rate 29.97 fps is not an integer.*integer"):
        check_dataset_fps(src)


def test_runner_refuses_non_integer_fps_before_any_stage(tmp_path: Path) -> None:
    from flowkit.etl.runner import ExtractOptions, load_pipeline, run_episode

    src = _frames_episode(tmp_path / "videos" / "ep1", "29.97")
    opts = ExtractOptions(input=tmp_path / "videos", out=tmp_path / "out")
    result = run_episode(src.spec, load_pipeline("default"), opts)
    assert not result.ok and result.stages == []
    assert "fps.txt" in result.error and "29.97" in result.error and "--no-dataset" in result.error
    # Without a dataset the rate is fine: the run gets past the check (and stops at the missing calibration).
    result = run_episode(src.spec, load_pipeline("default"), ExtractOptions(
        input=tmp_path / "videos", out=tmp_path / "out", write_dataset=False))
    assert "fps" not in result.error and "calibration" in result.error


def test_task_string_sources_in_order(tmp_path: Path) -> None:
    src = _frames_episode(tmp_path / "videos" / "suturing" / "ep1")
    folder = src.spec.path
    # Nothing written: the folder name, with a warning that says so and how to set the task.
    choice = resolve_task(src, {}, override=None)
    assert (choice.task, choice.origin) == ("suturing", "folder name")
    assert "'suturing'" in choice.warning and "meta.json" in choice.warning and "--task" in choice.warning
    (folder / "prompts.json").write_text(json.dumps({"task": "  pass the needle  "}))
    assert resolve_task(src, {}, override=None) == TaskChoice("pass the needle", "prompts.json")
    assert resolve_task(src, {"task_description": "tie a knot"}, override=None).task == "tie a knot"
    assert resolve_task(src, {"task": "tie a knot"}, override="cut").task == "cut"


def test_runner_records_the_resolved_task_and_warns(tmp_path: Path) -> None:
    from flowkit.etl.runner import ExtractOptions, _episode_meta

    src = _frames_episode(tmp_path / "videos" / "suturing" / "ep1")
    opts = ExtractOptions(input=tmp_path / "videos", out=tmp_path / "out")
    warnings: list[str] = []
    assert _episode_meta(src, opts, warnings) == {"task": "suturing"}
    assert len(warnings) == 1 and "folder name 'suturing'" in warnings[0]
    (src.spec.path / "meta.json").write_text(json.dumps({"task": "suture", "robot": "dvrk"}))
    warnings.clear()
    assert _episode_meta(src, opts, warnings) == {"task": "suture", "robot": "dvrk"} and warnings == []
