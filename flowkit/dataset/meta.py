"""flowkit's own metadata inside a LeRobot dataset: ``meta/flowkit/``.

- ``meta/flowkit/dataset.json``: format tag, flowkit version, the :class:`DatasetLayout` (K, N, H,
  n_tools, image size, n_arms), fps and video codec.
- ``meta/flowkit/episode_XXXXXX.json``: per LeRobot episode index, the source recording name, task,
  object-frame origin in the world, calibration, resolved pipeline config, quality figures, warnings.

LeRobot ignores this folder; :mod:`flowkit.dataset.writer` keys resumption on the ``source`` names.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from flowkit.dataset.features import DatasetLayout
from flowkit.errors import InputError

FLOWKIT_META_DIR = "meta/flowkit"
DATASET_META_NAME = "dataset.json"
EPISODE_META_PATTERN = "episode_{episode_index:06d}.json"
FORMAT_TAG = "flowkit.contact_flow/1"


def dataset_meta_path(root: str | Path) -> Path:
    """``<root>/meta/flowkit/dataset.json``."""
    return Path(root) / FLOWKIT_META_DIR / DATASET_META_NAME


def episode_meta_path(root: str | Path, episode_index: int) -> Path:
    """``<root>/meta/flowkit/episode_XXXXXX.json``."""
    return Path(root) / FLOWKIT_META_DIR / EPISODE_META_PATTERN.format(episode_index=episode_index)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON via a temporary file and a rename, so readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=2, sort_keys=False, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


LEROBOT_STATS_PATH = "meta/stats.json"


def sort_stats_json(root: str | Path) -> None:
    """Rewrite LeRobot's ``meta/stats.json`` under ``root`` with its keys sorted (same values, same format).

    LeRobot aggregates the statistics over a *set* of feature names, so the key order, and the bytes,
    changed with Python's hash seed from run to run: two equal datasets were never byte-identical. A
    missing file (nothing finalized yet) is left alone.
    """
    path = Path(root) / LEROBOT_STATS_PATH
    if not path.is_file():
        return
    data = json.loads(path.read_text(encoding="utf-8"))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=4, ensure_ascii=False, sort_keys=True)  # LeRobot's format, sorted
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


LEROBOT_JSON_FILES = ("meta/info.json", LEROBOT_STATS_PATH)


def check_lerobot_meta(root: str | Path) -> None:
    """Raise :class:`InputError` naming the file when LeRobot's JSON metadata under ``root`` is corrupt.

    LeRobot parses ``meta/info.json`` and ``meta/stats.json`` with a bare ``json.load``: a truncated file
    (a kill while someone else rewrote it, a full disk) surfaced as a ``JSONDecodeError`` traceback that
    named no file. Call before handing ``root`` to LeRobot; missing files are left to the caller.
    """
    for rel in LEROBOT_JSON_FILES:
        path = Path(root) / rel
        if not path.is_file():
            continue
        try:
            json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, RecursionError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
            raise InputError(
                f"{path}: corrupt JSON ({exc}); the dataset's metadata is damaged: restore the file from a copy, "
                "or delete the dataset and rerun flowkit extract (the stage cache makes that fast)"
            ) from None
        except OSError as exc:
            raise InputError(f"{path}: cannot read ({exc.strerror}); check its permissions") from None


def read_json(path: Path) -> dict[str, Any]:
    """Read a JSON object, raising :class:`InputError` naming the file when it is missing or broken."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"{path}: missing; this is not a flowkit dataset or it was not finalized") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable JSON ({exc}); rewrite the dataset") from exc
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def read_dataset_meta(root: str | Path) -> dict[str, Any]:
    """Parsed ``meta/flowkit/dataset.json``."""
    return read_json(dataset_meta_path(root))


def read_layout(root: str | Path) -> DatasetLayout:
    """The :class:`DatasetLayout` stored in ``meta/flowkit/dataset.json``."""
    path = dataset_meta_path(root)
    data = read_json(path)
    try:
        return DatasetLayout.from_json(data)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{path}: bad layout field ({exc!r}); rewrite the dataset") from exc


def read_episode_metas(root: str | Path) -> dict[int, dict[str, Any]]:
    """All ``meta/flowkit/episode_*.json`` files, by episode index."""
    folder = Path(root) / FLOWKIT_META_DIR
    out: dict[int, dict[str, Any]] = {}
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("episode_*.json")):
        data = read_json(path)
        out[int(data.get("episode_index", path.stem.split("_")[-1]))] = data
    return out
