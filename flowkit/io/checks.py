"""What a recording must provide before a LeRobot dataset is made of it, checked before any stage runs.

* :func:`check_dataset_fps`: LeRobot stores an integer frame rate, so a 29.97 fps recording is refused
  up front (naming the file and the fix) instead of after the whole extraction.
* :func:`resolve_task`: the episode's task string, from ``--task``, the recording's ``meta.json``
  (``task`` or ``task_description``) or ``prompts.json`` (``task``); the folder name is the last resort,
  and using it is a warning that says how to set the task, never silent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flowkit.errors import InputError
from flowkit.io.paths import FPS_NAME, PROMPTS_NAME, sidecar_dir
from flowkit.io.source import StereoSource

TASK_KEYS: tuple[str, ...] = ("task", "task_description")
"""Keys of ``meta.json`` read as the task string, in order (``prompts.json`` is read for ``task``)."""


FPS_INTEGER_TOLERANCE = 0.01
"""Largest distance (frames per second) from an integer that still counts as that integer: clears the
rounding of rates estimated from nanosecond stamps (30.0000003), refuses NTSC's 29.97. Stricter than the
dataset writer's rounding (:func:`flowkit.dataset.writer.dataset_fps`), which runs after the stages."""


def check_dataset_fps(source: StereoSource) -> int:
    """The integer frame rate LeRobot will store for ``source``; InputError when it has none.

    ``source.fps`` must be within ``FPS_INTEGER_TOLERANCE`` of a positive integer. The error names the
    file the rate came from and how to fix it (re-encode, ``fps.txt``, or ``--no-dataset``).
    """
    spec = source.spec
    fps = round(float(source.fps))
    if fps >= 1 and abs(float(source.fps) - fps) <= FPS_INTEGER_TOLERANCE:
        return fps
    fps_file = spec.path / FPS_NAME if spec.path.is_dir() else None
    if spec.kind == "frame_dirs":
        where = fps_file if fps_file is not None and fps_file.is_file() else spec.path
        fix = f"write an integer frame rate into {fps_file} (or pass fps=...)"
    elif spec.kind in ("video_pair", "sbs"):
        where = spec.files[0]
        fix = "re-encode at an integer rate, e.g. `ffmpeg -i IN -r 30 OUT.mp4` (each eye)"
    else:
        where = spec.files[0]
        fix = "re-record (or resample the topics) at an integer rate"
    raise InputError(
        f"{where}: frame rate {source.fps:.4g} fps is not an integer; LeRobot datasets need an integer fps: "
        f"{fix}, or run with --no-dataset to extract without writing a dataset"
    )


@dataclass(frozen=True)
class TaskChoice:
    """The task string of one episode, where it came from, and a warning when it was a fallback.

    ``origin``: ``"option"`` (``--task``), ``"meta.json"``, ``"prompts.json"`` or ``"folder name"``.
    """

    task: str
    origin: str
    warning: str | None = None


def _prompts_task(path: Path) -> str | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return None  # prompts.json is validated, with a proper error, by the stages that read it
    task = data.get("task") if isinstance(data, dict) else None
    return task.strip() if isinstance(task, str) and task.strip() else None


def resolve_task(source: StereoSource, meta: dict[str, Any], *, override: str | None) -> TaskChoice:
    """The LeRobot task string of ``source`` (module docstring gives the order).

    ``meta``: the recording's parsed ``meta.json`` ({} without one). ``override``: ``--task``. The folder
    fallback is the folder holding the episode (``videos/<task>/<episode>/`` gives ``<task>``; a file
    episode gives its folder), else the episode name, with a warning that says how to set the task.
    """
    if override:
        return TaskChoice(override, "option")
    for key in TASK_KEYS:
        value = meta.get(key)
        if isinstance(value, str) and value.strip():
            return TaskChoice(value.strip(), "meta.json")
    prompts = source.prompts_path()
    task = _prompts_task(prompts) if prompts is not None else None
    if task is not None:
        return TaskChoice(task, "prompts.json")
    spec = source.spec
    fallback = spec.path.parent.name or spec.name
    folder = sidecar_dir(spec.path)
    return TaskChoice(
        fallback,
        "folder name",
        f"episode {spec.name}: no task string in {folder / 'meta.json'} or {folder / PROMPTS_NAME}; the "
        f"LeRobot task is the folder name {fallback!r}; set it with {{\"task\": \"...\"}} in meta.json "
        f"(or \"task\" in prompts.json), or pass --task",
    )
