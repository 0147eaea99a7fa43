"""The contact-flow dataset of simulator recordings written from their ground truth (``gt/``), not extracted.

``flowkit sim dataset videos/ --out ds-true/`` writes, for every recording folder of ``flowkit sim
record``, the same features as ``flowkit extract`` (through the same writer,
:func:`flowkit.dataset.writer.write_dataset`), computed from the simulator's truth:

- queries: ``num_queries`` (K, the pipeline default 64) farthest-point samples of the object's visible
  ``gt/tracks_world_m.npy`` points at frame 0 (started at the point nearest their centroid, like
  :func:`flowkit.geometry.fps.farthest_point_sampling`), followed through the gt tracks (rigid: the body's
  surface sample; soft: the simulation node); their positions are known at every frame (coverage 1);
  visibility v_t is ``gt/track_visible.npy``;
- object cloud P_t: the visible gt points of frame t, resampled to ``num_points`` exactly as the
  ``pointclouds`` stage does (:func:`flowkit.etl.stages.pointclouds.resample_exact`);
- tools: the arms the recording's ``prompts.json`` names (the tools the extraction follows), in its
  order; jaw midpoint p^jaw_t from ``gt/jaw_points_world_m.npy`` with the ``tools`` stage's rule
  (``grasp_center``: halfway between the pivot and the tips' midpoint; ``tips``), closure g_t from
  ``gt/jaw_closed.npy``;
- contact c_t: Eqs. (3)-(4) with :func:`flowkit.etl.stages.contact.contact_evidence` and
  :func:`~flowkit.etl.stages.contact.contact_filter` (the functions the ``contact`` stage runs; the
  per-query maximum over tools), with ``ContactFilteredConfig``'s parameters;
- the object frame: identity orientation, origin at the centroid of the visible frame-0 gt points (the
  extraction uses the centroid of its frame-0 cloud); calibration and rectified frames as the extraction
  writes them (``calibration.json``, rectified with ``rectify_alpha``).

Episode names are the recording folder names, so an extracted and a true-label dataset of the same
folder hold the same episodes and frames (compare models on the same held-out seeds).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import (
    GT_DIR,
    EpisodeArrays,
    LazyEpisode,
    load_gt_actions,
    pad_queries,
    recording_robot_type,
)
from flowkit.dataset.writer import WriteResult, write_dataset
from flowkit.errors import ConfigError, InputError
from flowkit.etl.stages.contact import ContactFilteredConfig, contact_evidence, contact_filter
from flowkit.etl.stages.pointclouds import resample_exact
from flowkit.geometry.fps import farthest_point_sampling

TRUTH_SOURCE = "flowkit.sim.truth_dataset"


@dataclass(frozen=True, kw_only=True)
class TruthDatasetConfig:
    """``flowkit sim dataset`` options: sizes as the extraction pipeline's defaults, contact parameters as
    the ``contact: filtered`` stage's."""

    num_queries: int = 64
    """K, queries per episode (pipelines/default.yaml ``queries.num_queries``)."""
    num_points: int = 1024
    """N, object cloud points per frame (``pointclouds.num_points``)."""
    horizon: int = 16
    """H, future steps of the contact-flow targets (``dataset.horizon``)."""
    contact: ContactFilteredConfig = field(default_factory=ContactFilteredConfig)
    """Eq. (3)-(4) parameters (d_prox, lambda, alpha, gamma); ``positions``/``occluded_by_jaw`` unused."""
    midpoint: str = "grasp_center"
    """p^jaw: ``grasp_center`` (halfway between the pivot and the tips' midpoint) or ``tips``."""
    rectify_alpha: float = 0.0
    """``cv2.stereoRectify`` alpha of the written frames (the default pipeline's ``rectify.alpha``)."""
    writer: DatasetWriterConfig = field(default_factory=DatasetWriterConfig)
    """How the LeRobot dataset is written (``include_actions`` adds gt/ action labels)."""

    def __post_init__(self) -> None:
        for name in ("num_queries", "num_points", "horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"TruthDatasetConfig.{name} must be an integer >= 1, got {value!r}")
        if self.midpoint not in ("grasp_center", "tips"):
            raise ConfigError(f"TruthDatasetConfig.midpoint must be 'grasp_center' or 'tips', got {self.midpoint!r}")


def jaw_midpoint_world(jaw_points_world_m: np.ndarray, midpoint: str = "grasp_center") -> np.ndarray:
    """p^jaw from gt jaw keypoints (..., 3, 3) rows tip a, tip b, pivot (world, m) -> (..., 3), same frame."""
    pts = np.asarray(jaw_points_world_m, dtype=np.float64)
    tips = 0.5 * (pts[..., 0, :] + pts[..., 1, :])
    return tips if midpoint == "tips" else 0.5 * (tips + pts[..., 2, :])


def filtered_contact(
    queries_m: np.ndarray, visible: np.ndarray, jaw_mid_m: np.ndarray, closed: np.ndarray, cfg: ContactFilteredConfig
) -> np.ndarray:
    """c_t^i (T, K) in [0, 1]: Eqs. (3)-(4) per tool, the per-query maximum over tools, as the contact stage.

    ``queries_m`` (T, K, 3) and ``jaw_mid_m`` (T, n, 3) in the same frame (metres), ``visible`` (T, K) and
    ``closed`` (T, n) bool.
    """
    T, K = visible.shape
    contact = np.zeros((T, K))
    for i in range(jaw_mid_m.shape[1]):
        e = contact_evidence(queries_m, jaw_mid_m[:, i], d_prox_m=cfg.d_prox_mm * 1e-3, lambda_m=cfg.lambda_mm * 1e-3)
        c = contact_filter(e, closed[:, i], visible, alpha=cfg.alpha, gamma=cfg.gamma)
        contact = np.maximum(contact, c)
    return contact


def _load_json(path: Path) -> dict[str, Any]:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read it ({exc}); re-record the episode with flowkit sim record") from exc


def _load_gt(gt: Path, name: str) -> np.ndarray:
    path = gt / name
    if not path.is_file():
        raise InputError(f"{path}: missing; the true-label dataset needs {name} from flowkit sim record")
    return np.load(path)


def prompt_tool_arms(meta: dict[str, Any], prompts: dict[str, Any], folder: Path) -> list[int]:
    """Which arm of ``meta.json: arms`` each tool of ``prompts.json`` is, in the prompts' order (extracted tool i is
    the recording's arm ``result[i]``; every arm when the prompts name no tool)."""
    arms = list(meta.get("arms", []))
    tool_names = [t["name"] for t in prompts.get("tools", [])] or arms
    missing = [n for n in tool_names if n not in arms]
    if missing:
        raise InputError(f"{Path(folder) / 'prompts.json'}: tools {missing} are not arms of meta.json {arms}")
    return [arms.index(n) for n in tool_names]


def recording_tool_arms(folder: str | Path) -> list[int]:
    """:func:`prompt_tool_arms` of one ``flowkit sim record`` folder (reads its meta.json and prompts.json)."""
    folder = Path(folder)
    return prompt_tool_arms(_load_json(folder / "meta.json"), _load_json(folder / "prompts.json"), folder)


def truth_episode_arrays(folder: str | Path, cfg: TruthDatasetConfig) -> EpisodeArrays:
    """The writer's :class:`EpisodeArrays` of one ``flowkit sim record`` folder, from its ``gt/``."""
    from flowkit.calib.loaders import load_calibration
    from flowkit.calib.rectify import compute_rectification
    from flowkit.io import open_source
    from flowkit.io.discover import classify_episode_dir

    folder = Path(folder)
    gt = folder / GT_DIR
    meta = _load_json(folder / "meta.json")
    prompts = _load_json(folder / "prompts.json")
    tracks = _load_gt(gt, "tracks_world_m.npy").astype(np.float64)  # (T, M, 3) world
    visible = _load_gt(gt, "track_visible.npy").astype(bool)  # (T, M)
    jaw_closed = _load_gt(gt, "jaw_closed.npy").astype(bool)  # (T, A)
    jaw_pts = _load_gt(gt, "jaw_points_world_m.npy").astype(np.float64)  # (T, A, 3, 3)
    T = tracks.shape[0]
    if visible.shape != tracks.shape[:2] or jaw_closed.shape[0] != T or jaw_pts.shape[0] != T:
        raise InputError(f"{gt}: tracks {tracks.shape}, track_visible {visible.shape}, jaw_closed "
                         f"{jaw_closed.shape} and jaw_points {jaw_pts.shape} disagree on T; re-record the episode")
    if not visible[0].any():
        raise InputError(f"{gt / 'track_visible.npy'}: no object point is visible at frame 0; no queries to choose")

    # Object frame: identity orientation, origin at the centroid of the frame-0 object cloud.
    origin = tracks[0, visible[0]].mean(axis=0)
    seen0 = np.flatnonzero(visible[0])
    idx = seen0[farthest_point_sampling(tracks[0, seen0], cfg.num_queries)]  # (K',)
    queries = tracks[:, idx] - origin  # (T, K', 3), known at every frame
    vis_q = visible[:, idx]

    tools = prompt_tool_arms(meta, prompts, folder)
    tool_names = [meta["arms"][i] for i in tools]
    mid = jaw_midpoint_world(jaw_pts[:, tools], cfg.midpoint) - origin  # (T, n, 3)
    closed = jaw_closed[:, tools]
    contact = filtered_contact(queries, vis_q, mid, closed, cfg.contact)

    points = np.empty((T, cfg.num_points, 3), dtype=np.float32)
    count = np.zeros(T, dtype=np.int64)
    for t in range(T):
        rows, count[t] = resample_exact(tracks[t, visible[t]] - origin, cfg.num_points, fast=True)
        points[t] = rows

    calib = load_calibration(folder / "calibration.json")
    rect = compute_rectification(calib, alpha=cfg.rectify_alpha)
    spec = classify_episode_dir(folder)
    if spec is None:
        raise InputError(f"{folder}: no stereo videos found; re-record the episode with flowkit sim record")
    frames = (rect.rectify(f.left, f.right) for f in open_source(spec).frames())
    # kinematics unless switched off (None: when the recording has them), as extracted datasets do
    include = cfg.writer.include_actions
    actions = None if include is False else load_gt_actions(folder, required=bool(include))
    arrays = EpisodeArrays(
        name=spec.name, task=str(meta.get("task") or meta.get("task_name") or spec.name), fps=float(meta["fps"]),
        robot_type=recording_robot_type(meta),
        horizon=cfg.horizon, frames=frames, points_obj_m=points, count=count,
        queries_smooth_m=queries.astype(np.float32), coverage=np.ones(vis_q.shape, dtype=bool), visibility=vis_q,
        contact=contact.astype(np.float32), jaw_midpoint_obj_m=mid.astype(np.float32), jaw_closed=closed,
        origin_world_m=origin, calibration=calib.to_dict(),
        config={"source": TRUTH_SOURCE, "truth": _plain(asdict(cfg))},
        quality={"labels": "truth", "tools": tool_names},
        ee_pose_world=None if actions is None else actions[0], jaw_angle_rad=None if actions is None else actions[1],
    )
    return pad_queries(arrays, cfg.num_queries)


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return str(v) if isinstance(v, Path) else v


def recording_folders(videos: str | Path) -> list[Path]:
    """The ``flowkit sim record`` folders under ``videos`` (those with ``gt/`` and ``meta.json``), sorted;
    ``videos`` may itself be one."""
    videos = Path(videos)
    if not videos.is_dir():
        raise InputError(f"{videos}: not a folder; pass the output folder of flowkit sim record")
    cands = [videos] if (videos / GT_DIR).is_dir() else sorted(p for p in videos.iterdir() if p.is_dir())
    found = [p for p in cands if (p / GT_DIR).is_dir() and (p / "meta.json").is_file()]
    if not found:
        raise InputError(f"{videos}: no simulator recordings (folders with gt/ and meta.json); "
                         "record some with flowkit sim record")
    return found


def write_truth_dataset(videos: str | Path, out: str | Path, cfg: TruthDatasetConfig | None = None) -> WriteResult:
    """Write the true-label contact-flow dataset of every recording under ``videos`` into ``out``
    (resumable: recordings already in ``out`` are skipped)."""
    cfg = cfg or TruthDatasetConfig()
    sources = [LazyEpisode(name=p.name, loader=lambda p=p: truth_episode_arrays(p, cfg)) for p in recording_folders(videos)]
    repo_id = f"flowkit/{Path(out).absolute().name}"
    return write_dataset(Path(out), repo_id, sources, cfg.writer)


__all__ = [
    "TruthDatasetConfig",
    "filtered_contact",
    "jaw_midpoint_world",
    "prompt_tool_arms",
    "recording_folders",
    "recording_tool_arms",
    "truth_episode_arrays",
    "write_truth_dataset",
]
