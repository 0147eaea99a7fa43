"""Write contact-flow episodes as a LeRobot v3.0 dataset, resumably and crash-safely.

Everything goes through LeRobot's own API (``LeRobotDataset.create`` / reopen -> ``add_frame`` ->
``save_episode`` -> ``finalize``). Crash safety is stage and swap: each commit writes into
``<root>.staging/`` (a copy of ``<root>`` whose immutable ``data/`` and ``videos/`` files are hard links,
so a commit costs the new episodes plus ``meta/``), then renames ``<root>`` to ``<root>.previous``,
``<root>.staging`` to ``<root>`` and removes the previous copy. :func:`recover` turns any state a
crash can leave (at any of these points) back into a dataset LeRobot loads. Resumption is keyed by the
source recording names kept in ``meta/flowkit/episode_*.json``.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

import flowkit
from flowkit.dataset import backend, keys
from flowkit.dataset.checks import include_actions_for
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import EpisodeArrays, EpisodeSource, pad_queries
from flowkit.dataset.features import DatasetLayout, build_features
from flowkit.dataset.meta import (
    FORMAT_TAG,
    dataset_meta_path,
    episode_meta_path,
    read_dataset_meta,
    read_episode_metas,
    read_json,
    read_layout,
    write_json_atomic,
)
from flowkit.dataset.targets import episode_quality, episode_targets
from flowkit.errors import ConfigError, InputError, LockError
from flowkit.etl.cache import fsync_dir

log = logging.getLogger(__name__)

STAGING_SUFFIX = ".staging"
PREVIOUS_SUFFIX = ".previous"
LOCK_SUFFIX = ".lock"
# Written last into a staging folder; its presence means the staged dataset is complete.
COMPLETE_MARKER = ".flowkit_complete"
# Sub-folders of a LeRobot dataset whose files are never rewritten once a commit finalized them
# (a reopened dataset always starts new parquet/mp4 files), so staging may hard-link them.
_IMMUTABLE_DIRS = ("data", "videos")
# fps of a source may be non-integer (29.97); LeRobot stores integer fps. Farther than this from an
# integer is an error instead of a recorded warning.
_FPS_TOLERANCE = 0.05


@dataclass(frozen=True)
class WriteResult:
    """What one :func:`write_dataset` call did: the dataset ``root``, the recording names ``written``
    (in episode order) and ``skipped`` (already in the dataset), ``num_episodes`` now in it, and the
    ``frames_written`` and wall-clock ``seconds`` of this call (loading the cached arrays included)."""

    root: Path
    written: tuple[str, ...]
    skipped: tuple[str, ...]
    num_episodes: int
    frames_written: int = 0
    seconds: float = 0.0
    reencoded: tuple[str, ...] = ()
    """Recordings whose first encoding lost frames (LeRobot's streaming encoder drops frames when its
    queue is full) and that were written again without streaming encoding; they are in ``written``."""

    @property
    def frames_per_s(self) -> float:
        """Written frames per wall-clock second (0 when nothing was written)."""
        return self.frames_written / self.seconds if self.seconds > 0 and self.frames_written else 0.0


def staging_path(root: Path) -> Path:
    """``<root>.staging``: where a commit is written before the swap."""
    return root.with_name(root.name + STAGING_SUFFIX)


def previous_path(root: Path) -> Path:
    """``<root>.previous``: the old dataset during the swap."""
    return root.with_name(root.name + PREVIOUS_SUFFIX)


def recover(root: str | Path) -> None:
    """Bring ``root`` back to a consistent state after a crash during :func:`write_dataset`.

    Never deletes the only complete copy of a dataset:

    - ``<root>.previous`` beside an empty ``<root>`` (no files: e.g. made by a LeRobot load after a kill
      between the swap's two renames): the empty folder is removed and the case below applies.
    - ``<root>.previous`` and a complete ``<root>`` holding every episode of the previous copy: the swap
      finished; drop the previous copy. Any other ``<root>`` beside ``<root>.previous`` is an
      :class:`InputError` naming both folders; neither is touched.
    - ``<root>.previous`` without ``<root>``: the swap was interrupted between its two renames; move the
      staging folder in if it is complete, else put the previous dataset back.
    - a leftover ``<root>.staging``: an unfinished commit; remove it (its episodes are rewritten).
    """
    root = Path(root)
    staging, previous = staging_path(root), previous_path(root)
    if previous.exists():
        if root.is_dir() and not _has_files(root):
            log.warning("removing empty %s beside %s (the previous dataset is put back)", root, previous)
            shutil.rmtree(root)
        if root.exists():
            if not _is_dataset(root) or not _episode_sources(previous) <= _episode_sources(root):
                raise InputError(
                    f"{root} and {previous} both exist and {root} is not a complete copy of {previous}; "
                    f"flowkit deletes neither: keep the dataset you want as {root} (e.g. mv {root} "
                    f"{root.name}.other && mv {previous} {root}) and rerun"
                )
            shutil.rmtree(previous)
        elif (staging / COMPLETE_MARKER).is_file():
            os.rename(staging, root)
            shutil.rmtree(previous)
        else:
            os.rename(previous, root)
        log.warning("recovered %s after an interrupted write", root)
    if staging.exists():
        log.warning("removing unfinished commit %s; its episodes will be written again", staging)
        shutil.rmtree(staging)
    (root / COMPLETE_MARKER).unlink(missing_ok=True)


def check_output_root(root: str | Path) -> None:
    """Refuse, before any work, an output folder :func:`write_dataset` cannot write: a file, or a
    folder with files that is not a LeRobot dataset. A missing or empty folder is fine (the dataset
    is created there), and so is one an interrupted write left for :func:`recover`."""
    root = Path(root).absolute()
    if root.exists() and not root.is_dir():
        raise InputError(f"--out {root} is a file; pass a folder for the dataset")
    if previous_path(root).exists() or staging_path(root).exists():
        return  # recover() decides
    if root.is_dir() and _has_files(root) and not (root / "meta" / "info.json").is_file():
        raise InputError(
            f"--out {root} holds files but no LeRobot dataset (no meta/info.json); pass a new or empty "
            "folder, or the folder of an existing flowkit dataset to add episodes to it"
        )


def _has_files(path: Path) -> bool:
    """True when anything but (nested) empty folders is under ``path``."""
    return any(not p.is_dir() or p.is_symlink() for p in path.rglob("*"))


def _is_dataset(path: Path) -> bool:
    """A dataset a commit finished: LeRobot's ``meta/info.json`` and flowkit's ``dataset.json``."""
    return (path / "meta" / "info.json").is_file() and dataset_meta_path(path).is_file()


def _episode_sources(path: Path) -> set[str]:
    """Source names recorded under ``path`` (empty when its meta files are gone or unreadable, as in a
    previous copy whose removal was interrupted)."""
    try:
        return {str(m.get("source")) for m in read_episode_metas(path).values()}
    except (InputError, OSError):
        return set()


def written_sources(root: str | Path) -> dict[str, int]:
    """Source recording name -> episode index of every episode in the dataset at ``root``."""
    return {meta["source"]: idx for idx, meta in read_episode_metas(root).items()}


def write_dataset(
    root: str | Path,
    repo_id: str,
    episodes: Iterable[EpisodeSource],
    cfg: DatasetWriterConfig | None = None,
) -> WriteResult:
    """Add every episode of ``episodes`` not yet in the dataset at ``root`` (created if missing).

    ``episodes`` yields :class:`~flowkit.dataset.episode.EpisodeSource` objects (an
    :class:`EpisodeArrays`, a :class:`~flowkit.dataset.episode.LazyEpisode`, ...); a source whose
    ``name`` is already recorded in ``meta/flowkit`` is skipped without calling ``load()``. Episodes are
    committed ``cfg.commit_every`` at a time (or every ``cfg.commit_interval_s`` seconds) by stage and
    swap, so after a crash (even SIGKILL) ``root`` holds the last commit and rerunning the same call completes the dataset. When an episode fails, the
    episodes already written in its commit are kept and the error is re-raised. ``cfg`` None means
    ``DatasetWriterConfig()``.
    """
    cfg = DatasetWriterConfig() if cfg is None else cfg
    t0 = time.perf_counter()
    root = Path(root).absolute()  # "." or "ds/" still name a folder with siblings .staging/.previous
    _check_vcodec(cfg.vcodec)
    _quiet_libav()
    frames_written = 0
    written: list[str] = []
    skipped: list[str] = []
    reencoded: list[str] = []
    with _exclusive_lock(root):
        recover(root)
        check_output_root(root)
        known = set(written_sources(root)) if root.exists() else set()
        session: _StagedSession | None = None
        pending: list[EpisodeSource] = []  # the sources of the open commit, to re-encode them
        try:
            for source in episodes:
                name = source.name
                if name in known:
                    skipped.append(name)
                    log.info("episode %r already in %s; skipped", name, root)
                    continue
                if session is None:
                    session, pending = _StagedSession(root, repo_id, cfg), []
                arrays = source.load()
                pending.append(source)
                session.add(arrays)
                frames_written += arrays.num_frames
                known.add(name)
                written.append(name)
                if session.num_added >= cfg.commit_every or (
                    cfg.commit_interval_s is not None and session.age_s >= cfg.commit_interval_s
                ):
                    done, session = session, None
                    reencoded += _commit_checked(done, pending, root, repo_id, cfg)
        except BaseException:
            if session is not None:
                session.salvage()
            raise
        if session is not None:
            reencoded += _commit_checked(session, pending, root, repo_id, cfg)
    total = len(read_episode_metas(root)) if root.exists() else 0
    return WriteResult(root=root, written=tuple(written), skipped=tuple(skipped), num_episodes=total,
                       frames_written=frames_written, seconds=time.perf_counter() - t0,
                       reencoded=tuple(reencoded))


class FrameCountError(InputError):
    """A staged commit whose videos or parquet rows do not hold exactly each episode's frames."""

    def __init__(self, problems: list[str], episodes: list[str]):
        super().__init__("; ".join(problems))
        self.problems, self.episodes = problems, episodes


def _commit_checked(session: _StagedSession, pending: list[EpisodeSource], root: Path, repo_id: str,
                    cfg: DatasetWriterConfig) -> list[str]:
    """Commit ``session``; when its check finds lost frames (:meth:`_StagedSession.verify`), discard it and
    write the same episodes again once, without streaming encoding (which encodes from the frames saved
    to disk and never drops one). Returns the re-encoded names; a second mismatch, or sources that cannot
    be loaded twice (plain :class:`EpisodeArrays`, whose frame stream is consumed), fail with the reason."""
    try:
        session.commit()
        return []
    except FrameCountError as exc:
        session.discard()
        names = [s.name for s in pending]
        if any(isinstance(s, EpisodeArrays) for s in pending):
            raise InputError(
                f"{root}: episode(s) {names} were not written: {exc}; their frame streams are consumed, so "
                "they cannot be encoded again here: write them again (LazyEpisode sources are re-encoded "
                "automatically)"
            ) from exc
        log.warning("%s: %s; writing episode(s) %s again without streaming encoding", root, exc, names)
    retry = _StagedSession(root, repo_id, replace(cfg, streaming_encoding=False))
    try:
        for source in pending:
            retry.add(source.load())
        retry.commit()
    except FrameCountError as exc:
        retry.discard()
        raise InputError(f"{root}: episode(s) {names} were not written: encoding lost frames twice: {exc}") from exc
    except BaseException:
        retry.discard()
        raise
    return names


def _quiet_libav() -> None:
    """Keep FFmpeg's own logger at ERROR: LeRobot's encoders restore FFmpeg's default callback after each
    video, after which libx264 prints its end-of-stream statistics (a dozen lines per video) to stderr."""
    try:
        import av.logging

        av.logging.set_libav_level(av.logging.ERROR)
    except (ImportError, AttributeError):  # older PyAV without set_libav_level: only noise is at stake
        pass


def episode_frame_arrays(arrays: EpisodeArrays, *, include_actions: bool = False) -> dict[str, np.ndarray]:
    """Every non-video feature of one episode as (T, ...) arrays in the dataset's dtypes, never NaN.

    Computes the queries and contact-flow targets (Eqs. 1-2) with :func:`episode_targets`: a query not
    covered at t is written at its last covered position with visibility 0 (``query_known`` 1), or as 0
    with ``query_known`` 0 before its first covered frame; contact targets are kept while it is hidden; non-finite jaw midpoints as 0 with ``jaw_valid`` 0.
    """
    T = arrays.num_frames
    queries = np.asarray(arrays.queries_smooth_m, dtype=np.float64)
    finite_q = np.isfinite(queries).all(axis=-1)
    coverage = np.asarray(arrays.coverage, dtype=bool) & finite_q
    contact = np.clip(np.nan_to_num(np.asarray(arrays.contact, dtype=np.float64), nan=0.0), 0.0, 1.0)
    tg = episode_targets(queries, coverage, contact, arrays.horizon)

    points = np.asarray(arrays.points_obj_m, dtype=np.float32)
    count = np.asarray(arrays.count, dtype=np.int64)
    real = np.arange(arrays.num_points)[None, :] < count[:, None]  # (T, N)
    bad = real & ~np.isfinite(points).all(axis=-1)
    if bad.any():
        t, n = np.argwhere(bad)[0]
        raise InputError(
            f"episode {arrays.name!r}: points_obj_m[{t}, {n}] is not finite but lies within count={count[t]}; "
            "the cloud stage must resample only finite points"
        )
    points = np.where(np.isfinite(points), points, 0.0).astype(np.float32)

    jaw = np.asarray(arrays.jaw_midpoint_obj_m, dtype=np.float32)
    jaw_ok = np.isfinite(jaw).all(axis=-1)  # (T, n_tools)
    jaw = np.where(jaw_ok[..., None], jaw, 0.0).astype(np.float32)
    closed = np.asarray(arrays.jaw_closed, dtype=bool)

    out: dict[str, np.ndarray] = {
        keys.POINTCLOUD: points,
        keys.POINTCLOUD_COUNT: count.reshape(T, 1),
        keys.QUERIES: tg.queries_m,
        keys.QUERY_VISIBILITY: (np.asarray(arrays.visibility, dtype=bool) & coverage).astype(np.float32),
        keys.QUERY_KNOWN: tg.known.astype(np.float32),
        keys.CONTACT: contact.astype(np.float32),
        keys.CONTACT_FLOW: tg.targets,
        keys.CONTACT_FLOW_VALID: tg.flow_valid.astype(np.float32),
        keys.CONTACT_VALID: tg.contact_valid.astype(np.float32),
    }
    for tool in range(arrays.num_tools):
        out[keys.jaw_midpoint(tool)] = jaw[:, tool]
        out[keys.jaw_closed(tool)] = closed[:, tool : tool + 1].astype(np.float32)
        out[keys.jaw_valid(tool)] = jaw_ok[:, tool : tool + 1].astype(np.float32)
    if include_actions:
        if arrays.ee_pose_world is None:
            raise InputError(
                f"episode {arrays.name!r}: include_actions is set but the recording has no action labels "
                "(gt/ee_pose_world.npy, gt/jaw_angle_rad.npy); unset DatasetWriterConfig.include_actions"
            )
        state = action_state(arrays.ee_pose_world, arrays.jaw_angle_rad, arrays.origin_world_m)
        out[keys.STATE] = state
        out[keys.ACTION] = np.concatenate([state[1:], state[-1:]], axis=0)
    return out


def real_query_count(arrays: EpisodeArrays) -> int:
    """Queries of ``arrays`` that the extraction sampled, not padding (:func:`pad_queries` appends never
    covered ones so that every episode has the dataset's K): ``quality["num_queries"]`` when the caller
    recorded it before padding, else K less the trailing queries covered at no frame."""
    recorded = arrays.quality.get("num_queries") if isinstance(arrays.quality, dict) else None
    if isinstance(recorded, (int, np.integer)) and 0 <= int(recorded) <= arrays.num_queries:
        return int(recorded)
    covered = np.flatnonzero(np.asarray(arrays.coverage, dtype=bool).any(axis=0))
    return int(covered[-1]) + 1 if covered.size else 0


def action_state(
    ee_pose_world: np.ndarray, jaw_angle_rad: np.ndarray, origin_world_m: np.ndarray
) -> np.ndarray:
    """(T, 8 * n_arms) float32 per arm ``x, y, z`` (object frame, m), ``qx, qy, qz, qw``, ``jaw`` (rad).

    The object frame has identity orientation, so positions only shift by ``origin_world_m``; quaternion
    signs are kept continuous over time (q and -q are the same rotation).
    """
    from scipy.spatial.transform import Rotation

    pose = np.asarray(ee_pose_world, dtype=np.float64)
    T, n_arms = pose.shape[:2]
    pos = pose[..., :3, 3] - np.asarray(origin_world_m, dtype=np.float64)
    quat = Rotation.from_matrix(pose[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(T, n_arms, 4)
    for t in range(1, T):
        flip = np.sum(quat[t] * quat[t - 1], axis=-1) < 0
        quat[t, flip] *= -1
    jaw = np.asarray(jaw_angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([pos, quat, jaw], axis=-1).reshape(T, n_arms * 8).astype(np.float32)


def layout_of(arrays: EpisodeArrays, image_hw: tuple[int, int], *, include_actions: bool) -> DatasetLayout:
    """The :class:`DatasetLayout` an episode needs."""
    return DatasetLayout(
        K=arrays.num_queries,
        N=arrays.num_points,
        H=int(arrays.horizon),
        n_tools=arrays.num_tools,
        image_hw=image_hw,
        n_arms=arrays.num_arms if include_actions else None,
    )


def dataset_fps(source_fps: float, name: str) -> tuple[int, list[str]]:
    """Integer fps LeRobot stores for a source at ``source_fps``, and the warnings that implies."""
    fps = round(source_fps)
    if fps < 1 or abs(source_fps - fps) > _FPS_TOLERANCE:
        raise InputError(
            f"episode {name!r}: fps {source_fps} is not close to an integer; LeRobot datasets need integer "
            "fps: resample the recording (EpisodeArrays.fps)"
        )
    warnings = []
    if source_fps != fps:
        warnings.append(f"source fps {source_fps:g} stored as {fps} (LeRobot fps is an integer)")
        log.warning("episode %r: %s", name, warnings[-1])
    return fps, warnings


class _StagedSession:
    """One commit: a staging copy of the dataset, open for writing through LeRobot."""

    def __init__(self, root: Path, repo_id: str, cfg: DatasetWriterConfig) -> None:
        self.root, self.repo_id, self.cfg = root, repo_id, cfg
        self.staging = staging_path(root)
        self.started = time.perf_counter()
        self.num_added = 0
        self.dataset: Any = None
        self.layout: DatasetLayout | None = None
        self.fps: int | None = None
        self.robot_type: str | None = None  # LeRobot's meta/info.json robot_type of the dataset
        self.next_index = 0
        self.added: list[tuple[int, str, int]] = []  # (episode index, source name, frames) this commit
        self.video_backend = backend.resolve_video_backend(cfg.video_backend)
        if root.is_dir() and _has_files(root):  # an empty --out folder is a new dataset
            _clone(root, self.staging)
            self.layout = read_layout(self.staging)
            meta = read_dataset_meta(self.staging)
            self.fps = int(meta["fps"])
            self.robot_type = read_json(self.staging / "meta" / "info.json").get("robot_type")
            if meta.get("vcodec") != cfg.vcodec:
                log.warning(
                    "%s was encoded with %s; new episodes use %s", root, meta.get("vcodec"), cfg.vcodec
                )
            with backend.local_lerobot():
                self.dataset = backend.lerobot_dataset_class()(
                    repo_id,
                    root=self.staging,
                    **backend.supported_kwargs("init", self._encoder_kwargs(), required=self._required()),
                )
            self.next_index = int(self.dataset.meta.total_episodes)

    def _encoder_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {
            "video_backend": self.video_backend,
            "vcodec": self.cfg.vcodec,
            "batch_encoding_size": 1,
        }
        if self.cfg.streaming_encoding:
            kw["streaming_encoding"] = True
        if self.cfg.encoder_threads is not None:
            kw["encoder_threads"] = self.cfg.encoder_threads
        return kw

    def _required(self) -> tuple[str, ...]:
        return ("vcodec", "streaming_encoding", "encoder_threads")

    def _create(self, layout: DatasetLayout, fps: int, robot_type: str | None) -> None:
        cls = backend.lerobot_dataset_class()
        self.robot_type = self.cfg.robot_type or robot_type
        self.dataset = cls.create(
            repo_id=self.repo_id,
            fps=fps,
            root=self.staging,
            features=build_features(layout),
            robot_type=self.robot_type,
            use_videos=True,
            **backend.supported_kwargs("create", self._encoder_kwargs(), required=self._required()),
        )
        self.layout, self.fps = layout, fps
        write_json_atomic(
            dataset_meta_path(self.staging),
            {
                "format": FORMAT_TAG,
                "flowkit_version": flowkit.__version__,
                **layout.to_json(),
                "fps": fps,
                "vcodec": self.cfg.vcodec,
            },
        )

    @property
    def age_s(self) -> float:
        """Seconds since this commit began (opening the staging copy included)."""
        return time.perf_counter() - self.started

    def add(self, arrays: EpisodeArrays) -> None:
        """Write one episode (frames streamed, then ``save_episode``) and its meta/flowkit file."""
        fps, warnings = dataset_fps(arrays.fps, arrays.name)
        if self.layout is not None and arrays.num_queries < self.layout.K:
            log.info("episode %r: %d queries padded to the dataset's K=%d (never covered)",
                     arrays.name, arrays.num_queries, self.layout.K)
            arrays = pad_queries(arrays, self.layout.K)
        with_actions = include_actions_for(arrays, self.cfg.include_actions, self.layout)
        per_frame = episode_frame_arrays(arrays, include_actions=with_actions)
        frames = iter(arrays.frames)
        first = next(frames, None)
        if first is None:
            raise InputError(
                f"episode {arrays.name!r}: frames yielded no stereo pair; expected {arrays.num_frames}"
            )
        image_hw = _check_pair(arrays.name, 0, first, None)
        layout = layout_of(arrays, image_hw, include_actions=with_actions)
        if self.dataset is None:
            self._create(layout, fps, arrays.robot_type)
        if self.cfg.robot_type is None and arrays.robot_type not in (None, self.robot_type) and self.robot_type:
            warnings.append(f"recorded with robot {arrays.robot_type!r} but the dataset's robot_type is "
                            f"{self.robot_type!r} (meta/info.json); LeRobot keeps one robot_type per dataset")
            log.warning("episode %r: %s", arrays.name, warnings[-1])
        self._check_compatible(arrays.name, layout, fps)

        T = arrays.num_frames
        for t, pair in enumerate(_chain_first(first, frames)):
            if t >= T:
                raise InputError(
                    f"episode {arrays.name!r}: frames yielded more than T={T} stereo pairs "
                    "(T comes from points_obj_m); the frame stream and the arrays disagree"
                )
            if t > 0:
                _check_pair(arrays.name, t, pair, image_hw)
            left, right = pair
            frame = {key: value[t] for key, value in per_frame.items()}
            frame[keys.IMAGE_LEFT] = left
            frame[keys.IMAGE_RIGHT] = right
            frame[keys.TASK] = arrays.task
            try:
                self.dataset.add_frame(frame)
            except ValueError as exc:
                raise InputError(
                    f"episode {arrays.name!r}, frame {t}: LeRobot rejected the frame: {exc}"
                ) from exc
        if t + 1 != T:
            raise InputError(
                f"episode {arrays.name!r}: frames yielded {t + 1} stereo pairs but the arrays have T={T} frames"
            )
        save_kw = backend_save_kwargs(self.dataset, parallel_encoding=self.cfg.parallel_encoding)
        self.dataset.save_episode(**save_kw)

        index = self.next_index
        num_queries = real_query_count(arrays)  # padding is no query to lose
        real = slice(0, num_queries)
        quality = episode_quality(
            per_frame[keys.QUERY_VISIBILITY][:, real], per_frame[keys.CONTACT][:, real],
            per_frame[keys.CONTACT_FLOW_VALID][:, real],
        )
        quality["coverage_mean"] = float(np.mean(np.asarray(arrays.coverage, dtype=bool)[:, real]))
        write_json_atomic(
            episode_meta_path(self.staging, index),
            {
                "episode_index": index,
                "source": arrays.name,
                "task": arrays.task,
                "num_frames": T,
                "num_queries": num_queries,
                "source_fps": float(arrays.fps),
                "origin_world_m": [float(v) for v in np.asarray(arrays.origin_world_m)],
                "calibration": _jsonable(arrays.calibration, arrays.name, "calibration"),
                "config": _jsonable(arrays.config, arrays.name, "config"),
                "quality": {**_jsonable(arrays.quality, arrays.name, "quality"), **quality},
                "has_actions": with_actions,
                "robot_type": arrays.robot_type,
                "warnings": warnings,
                "flowkit_version": flowkit.__version__,
            },
        )
        self.added.append((index, arrays.name, T))
        self.next_index += 1
        self.num_added += 1
        log.info("episode %d <- %r (%d frames) staged in %s", index, arrays.name, T, self.staging)

    def _check_compatible(self, name: str, layout: DatasetLayout, fps: int) -> None:
        if layout != self.layout:
            raise InputError(
                f"episode {name!r} has layout {layout.to_json()} but the dataset {self.root} has "
                f"{self.layout.to_json()} (meta/flowkit/dataset.json); write it to a new dataset root"
            )
        if fps != self.fps:
            raise InputError(
                f"episode {name!r} runs at {fps} fps but the dataset {self.root} at {self.fps} "
                "(meta/flowkit/dataset.json: fps); resample it or write it to a new dataset root"
            )

    def commit(self) -> None:
        """Finalize LeRobot's writers, check every episode's frames (:meth:`verify`), mark the staging
        folder complete and swap it in. A failed check raises :class:`FrameCountError` before the swap,
        so the dataset at ``root`` is untouched."""
        backend.finalize(self.dataset)
        from flowkit.dataset.meta import sort_stats_json  # LeRobot's key order follows the hash seed

        sort_stats_json(self.staging)
        self.dataset = None
        problems = self.verify()
        if problems:
            raise FrameCountError(problems, [name for _, name, _ in self.added])
        images = self.staging / "images"
        if images.is_dir():
            shutil.rmtree(images)
        (self.staging / COMPLETE_MARKER).write_text("complete\n")
        _fsync_tree_dir(self.staging)
        previous = previous_path(self.root)
        if self.root.exists():
            os.rename(self.root, previous)
        os.rename(self.staging, self.root)
        fsync_dir(self.root.parent)
        if previous.exists():
            shutil.rmtree(previous)
        (self.root / COMPLETE_MARKER).unlink(missing_ok=True)
        log.info("committed %d episode(s) to %s", self.num_added, self.root)

    def verify(self) -> list[str]:
        """After ``finalize``: each episode of this commit has exactly its frames in the parquet data
        and in every video, read back from the staged files (LeRobot v3.0 layout), not from LeRobot's
        in-memory state. Returns one message per mismatch."""
        return verify_episode_frames(self.staging, {index: (name, T) for index, name, T in self.added})

    def discard(self) -> None:
        """Drop this commit's staging folder (``root`` is untouched)."""
        self.dataset = None
        if self.staging.exists():
            shutil.rmtree(self.staging)

    def salvage(self) -> None:
        """After a failure: keep the episodes this session already saved, drop the partial one."""
        try:
            if self.dataset is not None and self.num_added > 0:
                clear = getattr(self.dataset, "clear_episode_buffer", None)
                if callable(clear):
                    clear(delete_images=False)
                self.commit()
                return
        except Exception:  # the original error matters more; fall back to discarding
            log.exception("could not keep the episodes written before the failure")
        self.discard()


def verify_episode_frames(root: Path, expected: dict[int, tuple[str, int]]) -> list[str]:
    """Check episodes of the dataset at ``root`` against their frame counts ``{index: (name, T)}``.

    Per episode: ``meta/episodes`` ``length`` and ``dataset_to_index - dataset_from_index`` equal T, the
    data parquet files hold T rows with its ``episode_index``, and each video's
    ``to_timestamp - from_timestamp`` spans T frames at the dataset's fps. Per video file holding one of
    these episodes: its packets (one per encoded frame) number the sum of its episodes' lengths. A
    streaming encoder that dropped a frame fails the last two. Returns one message per mismatch.
    """
    import json

    import av
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    if not expected:
        return []
    info = json.loads((root / "meta" / "info.json").read_text())
    fps = float(info["fps"])
    episodes = _read_episode_rows(root)
    by_index = {int(r["episode_index"]): r for r in episodes}
    video_keys = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    problems: list[str] = []
    rows: dict[int, int] = {}
    for path in sorted((root / "data").glob("*/*.parquet")):
        col = pq.read_table(path, columns=["episode_index"]).column("episode_index")
        counts = pc.value_counts(col).to_pylist()
        for item in counts:
            rows[int(item["values"])] = rows.get(int(item["values"]), 0) + int(item["counts"])
    files: dict[tuple[str, int, int], int] = {}
    for r in episodes:  # frames each video file should hold, over all its episodes
        for key in video_keys:
            f = (key, int(r[f"videos/{key}/chunk_index"]), int(r[f"videos/{key}/file_index"]))
            files[f] = files.get(f, 0) + int(r["length"])
    touched: set[tuple[str, int, int]] = set()
    for index, (name, T) in sorted(expected.items()):
        r = by_index.get(index)
        if r is None:
            problems.append(f"episode {name!r} (index {index}) is missing from meta/episodes")
            continue
        span = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
        if int(r["length"]) != T or span != T:
            problems.append(f"episode {name!r}: meta/episodes says {r['length']} frames (index span {span}), "
                            f"expected {T}")
        if rows.get(index, 0) != T:
            problems.append(f"episode {name!r}: the parquet data holds {rows.get(index, 0)} rows, expected {T}")
        for key in video_keys:
            n = round((float(r[f"videos/{key}/to_timestamp"]) - float(r[f"videos/{key}/from_timestamp"])) * fps)
            if n != T:
                problems.append(f"episode {name!r}: video {key} holds {n} frames, expected {T}")
            touched.add((key, int(r[f"videos/{key}/chunk_index"]), int(r[f"videos/{key}/file_index"])))
    for key, chunk, file in sorted(touched):
        path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            packets = sum(1 for p in container.demux(stream) if p.size > 0)
        if packets != files[(key, chunk, file)]:
            problems.append(f"{path.relative_to(root)}: {packets} encoded frames, expected "
                            f"{files[(key, chunk, file)]} (the sum of its episodes' lengths)")
    return problems


def _read_episode_rows(root: Path) -> list[dict[str, Any]]:
    """The rows of ``meta/episodes/*/*.parquet`` without their stats columns."""
    import pyarrow.parquet as pq

    out: list[dict[str, Any]] = []
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        schema = pq.read_schema(path)
        cols = [c for c in schema.names if not c.startswith("stats/")]
        out.extend(pq.read_table(path, columns=cols).to_pylist())
    return out


def backend_save_kwargs(dataset: Any, *, parallel_encoding: bool) -> dict[str, Any]:
    """``save_episode`` keyword arguments the installed LeRobot accepts."""
    import inspect

    params = inspect.signature(dataset.save_episode).parameters
    return {"parallel_encoding": parallel_encoding} if "parallel_encoding" in params else {}


def _check_vcodec(vcodec: str) -> None:
    try:
        from lerobot.datasets.video_utils import VALID_VIDEO_CODECS
    except ImportError:  # other LeRobot layouts: let LeRobot itself complain
        return
    if vcodec not in VALID_VIDEO_CODECS:
        raise ConfigError(
            f"DatasetWriterConfig.vcodec {vcodec!r} is not one of LeRobot's codecs {sorted(VALID_VIDEO_CODECS)}"
        )


def _chain_first(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    yield first
    yield from rest


def _check_pair(name: str, t: int, pair: Any, image_hw: tuple[int, int] | None) -> tuple[int, int]:
    try:
        left, right = pair
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"episode {name!r}, frame {t}: frames must yield (left_rgb, right_rgb) pairs"
        ) from exc
    for side, img in (("left", left), ("right", right)):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            desc = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise InputError(
                f"episode {name!r}, frame {t}: {side} image is {desc}, expected (H, W, 3) uint8 RGB"
            )
    if left.shape != right.shape:
        raise InputError(
            f"episode {name!r}, frame {t}: left image is {left.shape} but right is {right.shape}; "
            "rectified pairs must share one size"
        )
    hw = (int(left.shape[0]), int(left.shape[1]))
    if image_hw is not None and hw != image_hw:
        raise InputError(f"episode {name!r}, frame {t}: image size {hw} differs from frame 0's {image_hw}")
    return hw


def _jsonable(value: Any, name: str, field: str) -> Any:
    """``value`` with numpy scalars/arrays turned into plain JSON types; InputError if impossible."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v, name, field) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, name, field) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), name, field)
    if isinstance(value, np.generic):
        return _jsonable(value.item(), name, field)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise InputError(
        f"episode {name!r}: EpisodeArrays.{field} holds a {type(value).__name__}, which is not JSON-able; "
        "pass plain dicts, lists, numbers and strings"
    )


def _clone(root: Path, staging: Path) -> None:
    """Copy ``root`` to ``staging``: hard links for data/ and videos/, real copies for the rest."""

    def link_or_copy(src: str, dst: str) -> str:
        if Path(src).relative_to(root).parts[0] in _IMMUTABLE_DIRS:
            try:
                os.link(src, dst)
                return dst
            except OSError:
                pass
        return shutil.copy2(src, dst)

    shutil.copytree(root, staging, copy_function=link_or_copy, ignore=shutil.ignore_patterns(COMPLETE_MARKER))


def _fsync_tree_dir(path: Path) -> None:
    """fsync the staging folder's files that LeRobot wrote this commit (meta/ and the newest files)."""
    for sub in path.rglob("*"):
        if sub.is_file() and sub.stat().st_nlink == 1:
            try:
                fd = os.open(sub, os.O_RDONLY)
                os.fsync(fd)
                os.close(fd)
            except OSError:
                pass
    fsync_dir(path)


@contextmanager
def _exclusive_lock(root: Path) -> Iterator[None]:
    lock_path = root.with_name(root.name + LOCK_SUFFIX)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as fh:  # flock is released by the kernel even on SIGKILL
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            raise LockError(
                f"{root}: another flowkit process is writing this dataset (lock {lock_path}); wait for it to finish"
            ) from exc
        yield
