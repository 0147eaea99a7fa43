"""What the dataset writer receives for one recording: :class:`EpisodeArrays`, plus lazy sources.

The extraction pipeline builds one :class:`EpisodeArrays` per recording. Frames are streamed (an
iterable of rectified stereo pairs, consumed once), every other input is a small per-frame array. All 3D
quantities are in the canonical object frame (identity orientation, origin ``origin_world_m`` in the
world), metres.

:func:`~flowkit.dataset.writer.write_dataset` takes any iterable of :class:`EpisodeSource` objects: a
``name`` known before any work is done (so already written recordings are skipped without extracting
them) and ``load()`` returning the arrays. :class:`EpisodeArrays` is itself a source; :class:`LazyEpisode`
wraps a loader callable.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from flowkit.errors import InputError

# Simulator ground-truth files of a recording (baselines only; never read on the SurgFlow path).
GT_DIR = "gt"
GT_EE_POSE = "ee_pose_world.npy"  # (T, n_arms, 4, 4) float, T_world_ee
GT_JAW_ANGLE = "jaw_angle_rad.npy"  # (T, n_arms) float, radians

# Contact slightly outside [0, 1] from float round-off is clipped; anything further is an error.
_CONTACT_SLACK = 1e-5


@runtime_checkable
class EpisodeSource(Protocol):
    """A recording the writer may add: ``name`` (unique source recording name) and ``load()``."""

    name: str

    def load(self) -> EpisodeArrays:
        """Return the recording's arrays (may run the extraction; called only if not yet written)."""
        ...


@dataclass(frozen=True, kw_only=True, eq=False)
class EpisodeArrays:
    """One recording's inputs to the dataset writer (T frames, K queries, N cloud points).

    Shapes and units:

    - ``frames``: iterable of ``(left_rgb, right_rgb)``, each (H_img, W_img, 3) uint8, rectified;
      exactly T pairs, streamed once.
    - ``points_obj_m``: (T, N, 3) float32, object cloud resampled to N points; ``count``: (T,) int, real
      points before resampling (rows are finite; non-finite rows beyond ``count`` are written as 0).
    - ``queries_smooth_m``: (T, K, 3) float32, B-spline-smoothed query positions q_t, NaN where not
      covered; ``coverage``: (T, K) bool, True where the smoothed track covers frame t.
    - ``visibility``: (T, K) bool, v_t^i (visible with valid, consistent depth).
    - ``contact``: (T, K) float32 in [0, 1], filtered contact c_t^i (Eq. 4).
    - ``jaw_midpoint_obj_m``: (T, n_tools, 3) float32 jaw midpoints p^jaw_t (NaN where the jaw was not
      located); ``jaw_closed``: (T, n_tools) bool, g_t.
    - ``origin_world_m``: (3,) the object frame's origin in the world frame, metres.
    - ``calibration``, ``config``: JSON-able dicts (stereo calibration; resolved pipeline config).
    - ``fps``: frames per second of the source video; ``task``: the episode's task string;
      ``horizon``: H of the contact-flow targets (from the pipeline config).
    - ``quality``: extra JSON-able quality figures from the pipeline, stored in the episode's meta file.
    - ``ee_pose_world`` (T, n_arms, 4, 4) and ``jaw_angle_rad`` (T, n_arms): optional simulator action
      labels (see :func:`load_gt_actions`), written as ``observation.state``/``action`` unless
      ``DatasetWriterConfig.include_actions`` is False.
    - ``robot_type``: the robot that made the recording (its ``meta.json`` ``robot``, e.g. ``dvrk``), or
      None when unknown; becomes LeRobot's ``robot_type`` in ``meta/info.json``.
    """

    name: str
    task: str
    fps: float
    horizon: int
    frames: Iterable[tuple[np.ndarray, np.ndarray]]
    points_obj_m: np.ndarray
    count: np.ndarray
    queries_smooth_m: np.ndarray
    coverage: np.ndarray
    visibility: np.ndarray
    contact: np.ndarray
    jaw_midpoint_obj_m: np.ndarray
    jaw_closed: np.ndarray
    origin_world_m: np.ndarray
    calibration: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    quality: dict[str, Any] = field(default_factory=dict)
    ee_pose_world: np.ndarray | None = None
    jaw_angle_rad: np.ndarray | None = None
    robot_type: str | None = None

    def __post_init__(self) -> None:
        where = f"episode {self.name!r}"
        if not self.name:
            raise InputError("EpisodeArrays.name must be the source recording name, got ''")
        if not self.task:
            raise InputError(f"{where}: EpisodeArrays.task is empty; give the task string of the recording")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputError(f"{where}: EpisodeArrays.fps must be > 0, got {self.fps!r}")
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise InputError(f"{where}: EpisodeArrays.horizon must be an integer >= 1, got {self.horizon!r}")
        T = self.num_frames
        shapes = {
            "points_obj_m": (self.points_obj_m, (T, None, 3)),
            "count": (self.count, (T,)),
            "queries_smooth_m": (self.queries_smooth_m, (T, None, 3)),
            "coverage": (self.coverage, (T, self.num_queries)),
            "visibility": (self.visibility, (T, self.num_queries)),
            "contact": (self.contact, (T, self.num_queries)),
            "jaw_midpoint_obj_m": (self.jaw_midpoint_obj_m, (T, None, 3)),
            "jaw_closed": (self.jaw_closed, (T, self.num_tools)),
            "origin_world_m": (self.origin_world_m, (3,)),
        }
        for name, (arr, expected) in shapes.items():
            _check_shape(where, name, np.asarray(arr), expected)
        if T < 1:
            raise InputError(f"{where}: the episode has no frames (points_obj_m is empty)")
        count = np.asarray(self.count)
        if (count < 0).any() or (count > self.num_points).any():
            raise InputError(
                f"{where}: count must lie in [0, N={self.num_points}], got range "
                f"[{count.min()}, {count.max()}]"
            )
        contact = np.asarray(self.contact, dtype=np.float64)
        if not np.isfinite(contact).all():  # was silently written as 0 (NaN) or 1 (inf)
            t, k = (int(i) for i in np.argwhere(~np.isfinite(contact))[0])
            raise InputError(
                f"{where}: contact[{t}, {k}] is {contact[t, k]}; contact must be a number in [0, 1] (Eq. 4) at "
                f"every frame and query ({int((~np.isfinite(contact)).sum())} non-finite value(s))"
            )
        finite = contact
        if finite.size and (finite.min() < -_CONTACT_SLACK or finite.max() > 1 + _CONTACT_SLACK):
            raise InputError(
                f"{where}: contact must lie in [0, 1] (Eq. 4), got range [{finite.min():.4g}, "
                f"{finite.max():.4g}]; check the contact stage's alpha/gamma"
            )
        if not np.isfinite(np.asarray(self.origin_world_m)).all():
            raise InputError(f"{where}: origin_world_m is not finite: {self.origin_world_m}")
        if self.robot_type is not None and (not isinstance(self.robot_type, str) or not self.robot_type):
            raise InputError(f"{where}: EpisodeArrays.robot_type must be a robot name or None, got {self.robot_type!r}")
        if (self.ee_pose_world is None) != (self.jaw_angle_rad is None):
            raise InputError(f"{where}: give both ee_pose_world and jaw_angle_rad, or neither")
        if self.ee_pose_world is not None:
            _check_shape(where, "ee_pose_world", np.asarray(self.ee_pose_world), (T, None, 4, 4))
            n_arms = np.asarray(self.ee_pose_world).shape[1]
            _check_shape(where, "jaw_angle_rad", np.asarray(self.jaw_angle_rad), (T, n_arms))

    # EpisodeSource protocol: an EpisodeArrays is its own, already loaded, source.
    def load(self) -> EpisodeArrays:
        """Return ``self`` (so EpisodeArrays can be passed wherever an :class:`EpisodeSource` is)."""
        return self

    @property
    def num_frames(self) -> int:
        """T."""
        return int(np.asarray(self.points_obj_m).shape[0])

    @property
    def num_points(self) -> int:
        """N."""
        return int(np.asarray(self.points_obj_m).shape[1])

    @property
    def num_queries(self) -> int:
        """K."""
        return int(np.asarray(self.queries_smooth_m).shape[1])

    @property
    def num_tools(self) -> int:
        """n_tools."""
        return int(np.asarray(self.jaw_midpoint_obj_m).shape[1])

    @property
    def num_arms(self) -> int | None:
        """Arms in the action labels, or None without labels."""
        return None if self.ee_pose_world is None else int(np.asarray(self.ee_pose_world).shape[1])


def pad_queries(arrays: EpisodeArrays, num_queries: int) -> EpisodeArrays:
    """``arrays`` with exactly ``num_queries`` queries: the missing ones appended as never covered.

    The queries stage samples fewer than ``queries.num_queries`` points when the frame-0 object mask has
    fewer valid pixels, but every episode of a dataset needs the same K. Padded queries are NaN, not
    covered, not visible and have contact 0, so their contact-flow targets are invalid (masked out).
    """
    from dataclasses import replace

    K = arrays.num_queries
    if K == num_queries:
        return arrays
    if K > num_queries:
        raise InputError(
            f"episode {arrays.name!r}: it has {K} queries but the dataset has K={num_queries}; extract it with "
            f"--set queries.num_queries={num_queries} or write it to a new dataset"
        )
    T, pad = arrays.num_frames, num_queries - K

    def grow(a, fill, dtype):
        a = np.asarray(a, dtype=dtype)
        return np.concatenate([a, np.full((T, pad) + a.shape[2:], fill, dtype=dtype)], axis=1)

    return replace(
        arrays,
        queries_smooth_m=grow(arrays.queries_smooth_m, np.nan, np.float32),
        coverage=grow(arrays.coverage, False, bool),
        visibility=grow(arrays.visibility, False, bool),
        contact=grow(arrays.contact, 0.0, np.float32),
    )


@dataclass(frozen=True)
class LazyEpisode:
    """An :class:`EpisodeSource` whose arrays are produced by ``loader()`` only when needed."""

    name: str
    loader: Callable[[], EpisodeArrays]

    def load(self) -> EpisodeArrays:
        """Run the loader and check it returned the recording this source names."""
        arrays = self.loader()
        if arrays.name != self.name:
            raise InputError(f"LazyEpisode {self.name!r}: its loader returned episode {arrays.name!r}")
        return arrays


def recording_robot_type(meta: dict[str, Any]) -> str | None:
    """LeRobot ``robot_type`` of a recording from its parsed ``meta.json``: the ``robot`` entry
    (``flowkit sim record`` writes e.g. ``"dvrk"``, ``"lapsurgie"``), else ``robot_type``; None when it
    names none."""
    for key in ("robot", "robot_type"):
        value = meta.get(key) if isinstance(meta, dict) else None
        if isinstance(value, str) and value.strip():
            return value.strip()
    return None


def load_gt_actions(recording_dir: str | Path, *, required: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """Read simulator action labels ``gt/ee_pose_world.npy`` (T, n_arms, 4, 4) and
    ``gt/jaw_angle_rad.npy`` (T, n_arms) of a recording folder; None when the folder has no ``gt/``, or
    (``required`` False) when ``gt/`` lacks either file."""
    gt = Path(recording_dir) / GT_DIR
    if not gt.is_dir():
        return None
    pose_path, jaw_path = gt / GT_EE_POSE, gt / GT_JAW_ANGLE
    if not required and not (pose_path.is_file() and jaw_path.is_file()):
        return None
    for path in (pose_path, jaw_path):
        if not path.is_file():
            raise InputError(f"{path}: missing; {gt} must hold both {GT_EE_POSE} and {GT_JAW_ANGLE}")
    try:
        return np.load(pose_path), np.load(jaw_path)
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{gt}: cannot read action labels ({exc}); re-export gt/ from the simulator"
        ) from exc


def _check_shape(where: str, name: str, arr: np.ndarray, expected: tuple[int | None, ...]) -> None:
    ok = arr.ndim == len(expected) and all(e is None or e == s for e, s in zip(expected, arr.shape))
    if not ok:
        spelled = "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
        raise InputError(f"{where}: EpisodeArrays.{name} has shape {arr.shape}, expected {spelled}")
