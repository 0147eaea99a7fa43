"""Merge flowkit datasets (one per task, say) into one multi-task LeRobot v3.0 dataset.

The LeRobot part (data, videos, ``meta/episodes``, tasks, stats) is LeRobot's own
``lerobot.datasets.aggregate.aggregate_datasets``, called through its public signature only. flowkit adds
what LeRobot does not know about:

- the checks, before anything is written, that the inputs can be merged (same K, N, H, tools, image size,
  fps, action labels, codec, robot type and LeRobot features; no source recording in two inputs), each
  failure naming the dataset, the field and the fix;
- ``meta/flowkit/``: ``dataset.json`` (the shared layout, plus ``merged_from``: each input's folder, its
  episode range in the merged dataset and its tasks) and one ``episode_XXXXXX.json`` per merged episode,
  renumbered (input i's episode e becomes ``offset_i + e``, inputs in the order given) with its task,
  source recording and provenance unchanged, and ``merged_from: {dataset, episode_index}``;
- a check that every merged episode holds exactly its frames in the parquet data and in both videos.

The merge is written into a hidden sibling folder of ``out`` and renamed into place at the end, so a
failure or a kill never leaves a partial dataset at ``out``.
"""

from __future__ import annotations

import inspect
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flowkit
from flowkit.dataset import backend
from flowkit.dataset.meta import (
    dataset_meta_path,
    episode_meta_path,
    read_dataset_meta,
    read_episode_metas,
    read_json,
    sort_stats_json,
    write_json_atomic,
)
from flowkit.errors import ConfigError, InputError

log = logging.getLogger(__name__)

# meta/flowkit/dataset.json fields that fix the features: (what it is, how to make an input agree).
_LAYOUT_FIELDS: dict[str, tuple[str, str]] = {
    "K": ("queries per frame", "extract it again with the same number of queries (--set queries...)"),
    "N": ("cloud points per frame", "extract it again with the same cloud size (--set cloud...)"),
    "H": ("horizon steps", "extract it again with the same horizon H"),
    "n_tools": ("tools", "merge only recordings with the same number of tools"),
    "image_hw": ("image size (height, width)", "extract it again at the same resolution"),
    "n_arms": (
        "arms of the action labels (null: no observation.state/action)",
        "write every input with or every input without action labels (DatasetWriterConfig.include_actions)",
    ),
    "fps": ("frames per second", "resample the recordings to one fps and extract them again"),
    "vcodec": ("video codec", "write every input with the same codec (videos are concatenated, not re-encoded)"),
}


@dataclass(frozen=True, kw_only=True)
class MergeConfig:
    """What :func:`merge_datasets` merges, and where to."""

    inputs: tuple[str, ...]
    """Dataset folders written by ``flowkit extract`` or ``flowkit sim dataset``, in merged episode order."""
    out: str
    """A new folder for the merged dataset; it must not exist."""
    repo_id: str = ""
    """LeRobot repo id of the merged dataset (default: ``local/<out folder name>``)."""
    file_size_mb: float | None = 1.0
    """Size from which LeRobot's aggregation starts a new data or video file (its ``data_files_size_in_mb``
    and ``video_files_size_in_mb``). Appending rewrites the growing output file, so larger files cost
    time quadratic in the inputs' file count: at 1 MB the output keeps about the inputs' files (two
    20-episode 320x240 datasets: 22 s, against 167 s with LeRobot's defaults, 100 and 200 MB).
    None: LeRobot's defaults."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", tuple(str(p) for p in self.inputs))
        if len(self.inputs) < 2:
            raise ConfigError(
                f"MergeConfig.inputs: got {len(self.inputs)} dataset(s), merging needs at least two: "
                "flowkit dataset merge DS1 DS2 ... --out MERGED"
            )
        if self.file_size_mb is not None and not self.file_size_mb > 0:
            raise ConfigError(f"MergeConfig.file_size_mb must be > 0 or None (LeRobot's defaults), got {self.file_size_mb!r}")
        if not self.out:
            raise ConfigError("MergeConfig.out is empty; pass --out MERGED (a new folder)")
        seen: dict[Path, str] = {}
        for p in self.inputs:
            resolved = Path(p).resolve()
            if resolved in seen:
                raise ConfigError(
                    f"MergeConfig.inputs: {p!r} and {seen[resolved]!r} are the same dataset; pass each dataset once"
                )
            seen[resolved] = p
        if Path(self.out).resolve() in seen:
            raise ConfigError(f"MergeConfig.out {self.out!r} is one of the inputs; pass a new folder for --out")


@dataclass(frozen=True)
class MergedInput:
    """One input of a merge: its folder, the merged index of its first episode, its episode and frame
    counts and its tasks."""

    root: Path
    first_episode: int
    num_episodes: int
    num_frames: int
    tasks: tuple[str, ...]


@dataclass(frozen=True)
class MergeResult:
    """What :func:`merge_datasets` wrote: the dataset ``root``, its ``inputs`` in order, and the wall-clock
    ``seconds`` the merge took (checks included)."""

    root: Path
    inputs: tuple[MergedInput, ...]
    seconds: float

    @property
    def num_episodes(self) -> int:
        """Episodes in the merged dataset."""
        return sum(i.num_episodes for i in self.inputs)

    @property
    def num_frames(self) -> int:
        """Frames in the merged dataset."""
        return sum(i.num_frames for i in self.inputs)

    @property
    def tasks(self) -> tuple[str, ...]:
        """Distinct tasks, in order of first appearance."""
        return tuple(dict.fromkeys(t for i in self.inputs for t in i.tasks))


@dataclass(frozen=True)
class _Input:
    root: Path
    info: dict[str, Any]
    flowkit: dict[str, Any]
    episodes: dict[int, dict[str, Any]]


def _read_input(path: str) -> _Input:
    """An input's LeRobot and flowkit metadata; :class:`InputError` naming what is missing when ``path``
    is not a complete flowkit dataset."""
    root = backend.check_local_dataset(path).absolute()
    flowkit_meta = dataset_meta_path(root)
    if not flowkit_meta.is_file():
        raise InputError(
            f"{root}: not a flowkit dataset ({flowkit_meta} missing); merge datasets written by "
            "flowkit extract or flowkit sim dataset"
        )
    info = read_json(root / "meta" / "info.json")
    episodes = read_episode_metas(root)
    total = int(info.get("total_episodes", -1))
    if sorted(episodes) != list(range(total)):
        missing = sorted(set(range(max(total, 0))) - set(episodes))
        raise InputError(
            f"{root}: meta/info.json has total_episodes={total} but meta/flowkit holds episode files "
            f"{sorted(episodes)[:5]}{'...' if len(episodes) > 5 else ''} (missing {missing[:5]}); "
            f"run flowkit validate {root} and rewrite the dataset"
        )
    return _Input(root, info, read_dataset_meta(root), episodes)


def _feature_difference(a: dict[str, Any], b: dict[str, Any]) -> str:
    """The first field where two LeRobot feature specs differ, as ``field: a vs b``."""
    for name in sorted(set(a) | set(b)):
        if a.get(name) != b.get(name):
            if isinstance(a.get(name), dict) and isinstance(b.get(name), dict):
                return f"{name}.{_feature_difference(a[name], b[name])}"
            return f"{name}: {b.get(name)!r} vs {a.get(name)!r}"
    return "equal"


def check_mergeable(inputs: list[_Input]) -> None:
    """Raise :class:`InputError` naming the dataset, the field and the fix unless every input has the
    first one's layout, fps, codec, robot type and LeRobot features, and no source recording appears twice."""
    first = inputs[0]
    for other in inputs[1:]:
        for name, (what, fix) in _LAYOUT_FIELDS.items():
            a, b = first.flowkit.get(name), other.flowkit.get(name)
            if a != b:
                raise InputError(
                    f"{other.root}: {name} ({what}) is {b!r} but {first.root} has {a!r} "
                    f"(meta/flowkit/dataset.json: {name}); datasets merge only when their features agree: {fix}"
                )
        for name in ("codebase_version", "robot_type"):
            a, b = first.info.get(name), other.info.get(name)
            if a != b:
                raise InputError(
                    f"{other.root}: {name} is {b!r} but {first.root} has {a!r} (meta/info.json: {name}); "
                    "LeRobot keeps one value per dataset: write the inputs with the same "
                    f"{'LeRobot version' if name == 'codebase_version' else 'DatasetWriterConfig.robot_type'}"
                )
        fa, fb = first.info.get("features", {}), other.info.get("features", {})
        for key in sorted(set(fa) | set(fb)):
            if key not in fa or key not in fb:
                has, lacks = (first, other) if key in fa else (other, first)
                raise InputError(
                    f"{lacks.root}: no feature {key!r} (meta/info.json: features) but {has.root} has it; "
                    "write both datasets with the same flowkit version and settings"
                )
            if fa[key] != fb[key]:
                raise InputError(
                    f"{other.root}: feature {key!r} differs from {first.root}'s "
                    f"({_feature_difference(fa[key], fb[key])}) (meta/info.json: features.{key}); "
                    "write both datasets with the same settings"
                )
    owner: dict[str, tuple[Path, int]] = {}
    for item in inputs:
        for index, meta in sorted(item.episodes.items()):
            source = str(meta.get("source"))
            if source in owner:
                root, other_index = owner[source]
                raise InputError(
                    f"{item.root}: episode {index} comes from recording {source!r} (meta/flowkit/"
                    f"episode_{index:06d}.json: source), as does episode {other_index} of {root}; a dataset "
                    "holds each recording once: merge datasets of different recordings (not the true- and "
                    "extracted-label datasets of the same ones)"
                )
            owner[source] = (item.root, index)


@contextmanager
def _nested_lists_for_pandas() -> Iterator[None]:
    """Let LeRobot's aggregation round-trip flowkit's (N, 3), (K, H, 4), ... features through pandas.

    ``aggregate_datasets`` reads each data parquet file with ``pd.read_parquet`` and writes it back with
    ``DataFrame.to_parquet``. While HuggingFace ``datasets``' Array2D-5D Arrow extension types are
    registered (importing LeRobot registers them), pandas reads those columns as ``datasets``'
    ``PandasArrayExtensionArray``, which pyarrow (26, with pandas 3) cannot write back: "ArrowTypeError:
    Did not pass numpy.dtype object". With the extension types unregistered for the call, pandas sees
    plain nested lists, they are written as such, and LeRobot's loader casts them to the features of
    ``meta/info.json`` as for any dataset. The registrations are restored afterwards.
    """
    import pyarrow as pa

    try:
        from datasets.features import features as hf_features
    except ImportError:  # no datasets: nothing registered
        yield
        return
    samples = [getattr(hf_features, f"Array{n}DExtensionType", None) for n in range(2, 6)]
    types = [cls(tuple(range(1, n + 1)), "int64") for n, cls in zip(range(2, 6), samples, strict=True) if cls]
    removed = []
    for ext in types:
        try:
            pa.unregister_extension_type(ext.extension_name)
            removed.append(ext)
        except (KeyError, pa.ArrowKeyError):  # not registered by this datasets version
            pass
    try:
        yield
    finally:
        for ext in removed:
            pa.register_extension_type(ext)


def _aggregate(inputs: list[_Input], repo_id: str, staged: Path, file_size_mb: float | None = None) -> None:
    """LeRobot's ``aggregate_datasets`` over the inputs into ``staged`` (which must not exist); the file
    sizes are passed where the installed version takes them."""
    from lerobot.datasets.aggregate import aggregate_datasets

    kwargs: dict[str, Any] = {
        "repo_ids": [f"local/{i.root.name}" for i in inputs],
        "aggr_repo_id": repo_id,
        "roots": [i.root for i in inputs],
        "aggr_root": staged,
    }
    accepted = inspect.signature(aggregate_datasets).parameters
    missing = [name for name in kwargs if name not in accepted]
    if missing:
        raise ConfigError(
            f"the installed lerobot's aggregate_datasets() takes no {missing} argument(s); flowkit supports "
            "lerobot >= 0.4.4, < 0.7: install a supported version"
        )
    if file_size_mb is not None:
        sizes = {"data_files_size_in_mb": file_size_mb, "video_files_size_in_mb": file_size_mb}
        kwargs.update({k: v for k, v in sizes.items() if k in accepted})
    with backend.local_lerobot(), _nested_lists_for_pandas():
        try:
            aggregate_datasets(**kwargs)
        except ValueError as exc:  # LeRobot's own compatibility checks (fps, robot_type, features)
            raise InputError(f"LeRobot refused to merge {[str(i.root) for i in inputs]}: {exc}") from exc


def _write_flowkit_meta(inputs: list[_Input], staged: Path) -> tuple[MergedInput, ...]:
    """``meta/flowkit/`` of the merged dataset: renumbered episode files and ``dataset.json``."""
    merged: list[MergedInput] = []
    offset = 0
    for item in inputs:
        for index, meta in sorted(item.episodes.items()):
            new = {**meta, "episode_index": offset + index,
                   "merged_from": {"dataset": str(item.root), "episode_index": index}}
            write_json_atomic(episode_meta_path(staged, offset + index), new)
        tasks = tuple(dict.fromkeys(str(m.get("task")) for _, m in sorted(item.episodes.items())))
        frames = sum(int(m.get("num_frames", 0)) for m in item.episodes.values())
        merged.append(MergedInput(item.root, offset, len(item.episodes), frames, tasks))
        offset += len(item.episodes)
    write_json_atomic(
        dataset_meta_path(staged),
        {
            **inputs[0].flowkit,
            "flowkit_version": flowkit.__version__,
            "merged_from": [
                {"dataset": str(m.root), "episodes": [m.first_episode, m.first_episode + m.num_episodes],
                 "tasks": list(m.tasks)}
                for m in merged
            ],
        },
    )
    return tuple(merged)


def merge_datasets(cfg: MergeConfig) -> MergeResult:
    """Merge ``cfg.inputs`` into a new dataset at ``cfg.out`` (see the module docstring).

    Episodes keep their task, source recording and every ``meta/flowkit`` field; input i's episode e
    becomes episode ``offset_i + e``. Inputs are only read. Raises :class:`InputError` (nothing written)
    for an input that is not a flowkit dataset, inputs whose features differ, a recording in two inputs,
    or an ``out`` that exists; any later failure removes the partial output.
    """
    from flowkit.dataset.writer import verify_episode_frames

    t0 = time.perf_counter()
    out = Path(cfg.out).absolute()
    if out.exists() or out.is_symlink():
        raise InputError(f"--out {out} exists; merging writes a new dataset: pass a new folder or remove it")
    inputs = [_read_input(p) for p in cfg.inputs]
    check_mergeable(inputs)
    repo_id = cfg.repo_id or f"local/{out.name}"
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.merging-"))
    staged = work / out.name
    try:
        _aggregate(inputs, repo_id, staged, cfg.file_size_mb)
        sort_stats_json(staged)  # LeRobot's key order follows the hash seed
        merged = _write_flowkit_meta(inputs, staged)
        expected = {
            part.first_episode + index: (str(m.get("source")), int(m.get("num_frames", -1)))
            for item, part in zip(inputs, merged, strict=True) for index, m in item.episodes.items()
        }
        problems = verify_episode_frames(staged, expected)
        if problems:
            raise InputError(f"{out}: the merged dataset lost frames ({'; '.join(problems[:3])}); nothing was "
                             "written: check the inputs with flowkit validate and merge again")
        if out.exists():
            raise InputError(f"--out {out} appeared while merging; nothing was written: pass a new folder")
        os.rename(staged, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result = MergeResult(out, merged, time.perf_counter() - t0)
    log.info("merged %d datasets (%d episodes, %d frames, tasks %s) into %s in %.1f s", len(inputs),
             result.num_episodes, result.num_frames, list(result.tasks), out, result.seconds)
    return result
