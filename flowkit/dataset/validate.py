"""Check a flowkit dataset against ``schemas/dataset.schema.json`` and LeRobot's own loader.

:func:`validate` never raises for a bad dataset: it returns a :class:`ValidationReport` listing each
problem with where it is (file or episode), the feature, what is wrong and how to fix it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.dataset import keys
from flowkit.dataset.features import DatasetLayout, expected_features, load_schema
from flowkit.dataset.meta import dataset_meta_path, episode_meta_path, read_episode_metas
from flowkit.dataset.reader import episode_arrays, episode_bounds, load_dataset
from flowkit.errors import FlowkitError

_REWRITE = "rewrite the dataset with flowkit.dataset.write_dataset"
# Frames listed per issue before "...".
_MAX_FRAMES_SHOWN = 5


@dataclass(frozen=True)
class Issue:
    """One problem: ``where`` (a file, or ``episode 3 (source 'rec_a')``), ``feature`` (None if not
    feature-specific), ``message`` (what is wrong) and ``fix`` (what to do)."""

    where: str
    feature: str | None
    message: str
    fix: str
    episode: int | None = None

    def __str__(self) -> str:
        feature = f" [{self.feature}]" if self.feature else ""
        return f"{self.where}{feature}: {self.message}; fix: {self.fix}"


@dataclass(frozen=True)
class ValidationReport:
    """Result of :func:`validate`: ``issues`` (empty when the dataset is valid) and the ``checks`` run."""

    root: Path
    issues: tuple[Issue, ...]
    checks: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        """True when no issue was found."""
        return not self.issues

    def render(self) -> str:
        """Plain-text report, one line per issue."""
        if self.ok:
            return f"{self.root}: valid flowkit dataset ({len(self.checks)} checks passed)"
        lines = [f"{self.root}: {len(self.issues)} problem(s)"]
        lines += [f"  - {issue}" for issue in self.issues]
        return "\n".join(lines)


def validate(
    root: str | Path, *, decode_videos: bool = True, video_backend: str | None = None
) -> ValidationReport:
    """Validate the dataset at ``root``.

    Checks: LeRobot v3.0 ``meta/info.json``; ``meta/flowkit/dataset.json`` and one
    ``meta/flowkit/episode_XXXXXX.json`` per episode against the schema's ``$defs``; every feature of
    the schema present with its dtype and shape; loading with ``LeRobotDataset``; per episode, finite
    values, ranges (contact in [0, 1], ...), {0, 1} masks, targets zero where invalid; and with
    ``decode_videos`` the first and last frame of both videos decode to the right size.
    """
    root = Path(root)
    issues: list[Issue] = []
    checks: list[str] = []
    schema = load_schema()

    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        issues.append(Issue(str(info_path), None, "missing: not a LeRobot dataset", _REWRITE))
        return ValidationReport(root, tuple(issues), tuple(checks))
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        issues.append(Issue(str(info_path), None, f"unreadable ({exc})", _REWRITE))
        return ValidationReport(root, tuple(issues), tuple(checks))
    checks.append("info.json")
    version = schema.get("x-flowkit-lerobot-codebase-version", "v3.0")
    if info.get("codebase_version") != version:
        issues.append(
            Issue(
                str(info_path),
                None,
                f"codebase_version is {info.get('codebase_version')!r}, expected {version!r}",
                "convert it with LeRobot's v3.0 conversion script or rewrite it",
            )
        )

    layout = _check_dataset_meta(root, schema, issues, checks)
    if layout is None:
        return ValidationReport(root, tuple(issues), tuple(checks))
    expected = expected_features(layout)
    _check_features(info_path, info.get("features", {}), expected, issues, checks)

    metas = _check_episode_metas(root, schema, int(info.get("total_episodes", 0)), issues, checks)

    try:
        dataset = load_dataset(root, video_backend=video_backend)
    except Exception as exc:  # noqa: BLE001 - any loader failure is a finding
        issues.append(
            Issue(str(root), None, f"LeRobotDataset cannot load it ({type(exc).__name__}: {exc})", _REWRITE)
        )
        return ValidationReport(root, tuple(issues), tuple(checks))
    checks.append("LeRobotDataset loads")
    for index, meta in metas.items():
        if index >= dataset.meta.total_episodes:
            continue
        start, stop = episode_bounds(dataset, index)
        if meta.get("num_frames") != stop - start:
            issues.append(
                Issue(
                    str(episode_meta_path(root, index)),
                    None,
                    f"num_frames {meta.get('num_frames')} but LeRobot holds {stop - start} frames",
                    _REWRITE,
                    index,
                )
            )
    numeric = [
        k for k, spec in expected.items() if spec["dtype"] != "video" and k in dataset.hf_dataset.column_names
    ]
    for index in range(dataset.meta.total_episodes):
        source = metas.get(index, {}).get("source", "?")
        where = f"episode {index} (source {source!r})"
        arrays = episode_arrays(dataset, index, numeric)
        for key in numeric:
            _check_values(where, index, key, arrays[key], expected[key], arrays, issues)
        checks.append(f"values of episode {index}")
        if decode_videos:
            _check_videos(where, index, dataset, layout, issues)
            checks.append(f"videos of episode {index}")
    return ValidationReport(root, tuple(issues), tuple(checks))


def _check_dataset_meta(
    root: Path, schema: dict, issues: list[Issue], checks: list[str]
) -> DatasetLayout | None:
    path = dataset_meta_path(root)
    if not path.is_file():
        issues.append(Issue(str(path), None, "missing: written by flowkit on the first commit", _REWRITE))
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        issues.append(Issue(str(path), None, f"unreadable JSON ({exc})", _REWRITE))
        return None
    errors = _schema_errors(data, schema, "dataset_meta")
    for err in errors:
        issues.append(
            Issue(str(path), None, err, "restore the field as meta/flowkit/dataset.json documents it")
        )
    if errors:
        return None
    checks.append("meta/flowkit/dataset.json")
    return DatasetLayout.from_json(data)


def _check_features(
    info_path: Path, actual: dict, expected: dict, issues: list[Issue], checks: list[str]
) -> None:
    for key, spec in expected.items():
        if key not in actual:
            issues.append(
                Issue(str(info_path), key, "feature missing from meta/info.json features", _REWRITE)
            )
            continue
        ft = actual[key]
        if ft.get("dtype") != spec["dtype"]:
            issues.append(
                Issue(str(info_path), key, f"dtype {ft.get('dtype')!r}, expected {spec['dtype']!r}", _REWRITE)
            )
        shape = tuple(int(s) for s in ft.get("shape", ()))
        if shape != spec["shape"]:
            issues.append(Issue(str(info_path), key, f"shape {shape}, expected {spec['shape']}", _REWRITE))
    checks.append("features")


def _check_episode_metas(
    root: Path, schema: dict, total_episodes: int, issues: list[Issue], checks: list[str]
) -> dict:
    try:
        metas = read_episode_metas(root)
    except FlowkitError as exc:
        issues.append(Issue(str(root / "meta" / "flowkit"), None, str(exc), _REWRITE))
        return {}
    sources: dict[str, int] = {}
    for index in range(total_episodes):
        path = episode_meta_path(root, index)
        if index not in metas:
            issues.append(Issue(str(path), None, f"missing for episode {index}", _REWRITE, episode=index))
            continue
        meta = metas[index]
        for err in _schema_errors(meta, schema, "episode_meta"):
            issues.append(
                Issue(str(path), None, err, "restore the field as docs/dataset.md documents it", index)
            )
        src = meta.get("source")
        if src in sources:
            issues.append(
                Issue(
                    str(path),
                    None,
                    f"source {src!r} also recorded as episode {sources[src]}",
                    "remove the duplicate episode (resumption keys on source names)",
                    index,
                )
            )
        sources[src] = index
    extra = sorted(set(metas) - set(range(total_episodes)))
    for index in extra:
        issues.append(
            Issue(
                str(episode_meta_path(root, index)),
                None,
                "no such LeRobot episode",
                "delete the stray file",
                index,
            )
        )
    checks.append("meta/flowkit/episode_*.json")
    return metas


def _check_values(
    where: str, index: int, key: str, value: np.ndarray, spec: dict, arrays: dict, issues: list
) -> None:
    value = np.asarray(value)
    if value.ndim == 1 and spec["shape"] == (1,):
        value = value[:, None]
    if value.shape[1:] != spec["shape"]:
        issues.append(
            Issue(where, key, f"stored shape {value.shape[1:]}, expected {spec['shape']}", _REWRITE, index)
        )
        return
    flat = value.reshape(value.shape[0], -1).astype(np.float64)
    if spec.get("finite"):
        bad = ~np.isfinite(flat)
        if bad.any():
            issues.append(
                Issue(
                    where,
                    key,
                    f"{int(bad.sum())} non-finite values at frames {_frames(bad)}",
                    "write 0 with a 0 mask instead of NaN/inf; " + _REWRITE,
                    index,
                )
            )
            flat = np.where(bad, 0.0, flat)
    if "range" in spec:
        lo, hi = spec["range"]
        _range_issue(where, index, key, flat, lo, hi, issues)
    if "values" in spec:
        bad = ~np.isin(flat, np.asarray(spec["values"], dtype=np.float64))
        if bad.any():
            issues.append(
                Issue(
                    where,
                    key,
                    f"{int(bad.sum())} values not in {spec['values']} at frames {_frames(bad)}",
                    f"store the mask as exactly {spec['values']}; " + _REWRITE,
                    index,
                )
            )
    for channel, (lo, hi) in spec.get("channel_range", {}).items():
        _range_issue(
            where,
            index,
            f"{key}[..., {channel}]",
            value[..., int(channel)].reshape(len(value), -1),
            lo,
            hi,
            issues,
        )
    zero_where = spec.get("zero_where")
    # A mask key for the whole value, or {channel: mask key} (contact_flow: displacement and contact
    # channels have their own validity).
    per_channel = (
        {int(c): m for c, m in zero_where.items()} if isinstance(zero_where, dict) else {None: zero_where}
    ) if zero_where else {}
    for channel, mask_key in per_channel.items():
        if mask_key not in arrays:
            continue
        invalid = np.asarray(arrays[mask_key]) == 0  # (T, K, H) for contact_flow
        part = value if channel is None else value[..., channel]
        nonzero = (
            invalid[..., None] & (part != 0) if part.ndim == invalid.ndim + 1 else invalid & (part != 0)
        )
        if nonzero.any():
            per_frame = nonzero.reshape(len(value), -1)
            part_name = "" if channel is None else f" in channel {channel}"
            issues.append(
                Issue(
                    where,
                    key,
                    f"{int(per_frame.sum())} nonzero entries{part_name} where {mask_key} is 0, frames "
                    f"{_frames(per_frame)}",
                    "targets must be exactly 0 where invalid; " + _REWRITE,
                    index,
                )
            )


def _range_issue(
    where: str, index: int, key: str, flat: np.ndarray, lo: float, hi: float, issues: list
) -> None:
    bad = (flat < lo) | (flat > hi)
    if bad.any():
        issues.append(
            Issue(
                where,
                key,
                f"{int(bad.sum())} values outside [{lo:g}, {hi:g}] (min {flat.min():.4g}, "
                f"max {flat.max():.4g}) at frames {_frames(bad)}",
                f"values must lie in [{lo:g}, {hi:g}]; " + _REWRITE,
                index,
            )
        )


def _check_videos(where: str, index: int, dataset: Any, layout: DatasetLayout, issues: list) -> None:
    start, stop = episode_bounds(dataset, index)
    h, w = layout.image_hw
    for frame in sorted({start, stop - 1}):
        try:
            item = dataset[frame]
        except Exception as exc:  # noqa: BLE001 - a decode failure is a finding
            issues.append(
                Issue(
                    where,
                    None,
                    f"frame {frame - start} does not decode ({type(exc).__name__}: {exc})",
                    "re-encode the videos: " + _REWRITE,
                    index,
                )
            )
            return
        for key in keys.IMAGE_KEYS:
            shape = tuple(item[key].shape)
            if shape != (3, h, w):
                issues.append(
                    Issue(
                        where,
                        key,
                        f"frame {frame - start} decodes as {shape}, expected {(3, h, w)}",
                        _REWRITE,
                        index,
                    )
                )


def _frames(bad: np.ndarray) -> str:
    frames = np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1)).tolist()
    shown = ", ".join(str(f) for f in frames[:_MAX_FRAMES_SHOWN])
    return f"[{shown}{', ...' if len(frames) > _MAX_FRAMES_SHOWN else ''}]"


def _schema_errors(instance: Any, schema: dict, definition: str) -> list[str]:
    """Messages of every JSON-Schema violation of ``instance`` against ``schema['$defs'][definition]``."""
    sub = {"$schema": schema.get("$schema"), "$defs": schema["$defs"], "$ref": f"#/$defs/{definition}"}
    try:
        import jsonschema
    except ImportError:  # minimal fallback: required keys only
        required = schema["$defs"][definition].get("required", [])
        return [
            f"missing field {k!r}" for k in required if not isinstance(instance, dict) or k not in instance
        ]
    validator = jsonschema.Draft202012Validator(sub)
    out = []
    for err in sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path)):
        path = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        out.append(f"field {path}: {err.message}")
    return out
