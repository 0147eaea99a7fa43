"""The stereo-source interface every recording form implements, and the episode description.

A :class:`StereoSource` streams raw (unrectified) RGB stereo pairs lazily; nothing here holds a whole
recording in memory. Concrete sources live next to their format (:mod:`flowkit.io.video`,
:mod:`flowkit.io.frames`, :mod:`flowkit.io.mcap`, :mod:`flowkit.io.rosbag`) and register themselves by ``EpisodeSpec.kind``.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flowkit.io.paths import find_calibration, find_prompts

if TYPE_CHECKING:
    from flowkit.calib.stereo import StereoCalibration

EPISODE_KINDS: tuple[str, ...] = ("video_pair", "sbs", "frame_dirs", "mcap", "rosbag1", "rosbag2")

# Bytes hashed from the head and from the tail of each file by StereoSource.fingerprint(); frame folders
# hold thousands of files, so each contributes less.
_FINGERPRINT_BYTES_FEW = 1 << 16
_FINGERPRINT_BYTES_MANY = 1 << 12
_FINGERPRINT_MANY_FILES = 16


@dataclass(frozen=True)
class StereoFrame:
    """One raw stereo pair.

    ``index``: 0-based frame index within the episode. ``stamp_s``: seconds since the episode's first
    frame. ``left``/``right``: (H, W, 3) uint8 RGB, raw (unrectified) images of the same size.
    """

    index: int
    stamp_s: float
    left: np.ndarray
    right: np.ndarray


@dataclass(frozen=True)
class EpisodeSpec:
    """Where one stereo recording is and which form it has, as found by :func:`discover_episodes`.

    ``name``: episode id (folder or file stem), unique within one discovery. ``path``: the episode folder,
    or the file for single-file episodes. ``kind``: one of ``EPISODE_KINDS``. ``files``: the files that
    carry the frames, in a stable order (used for fingerprinting).
    """

    name: str
    path: Path
    kind: str
    files: tuple[Path, ...]

    def __post_init__(self) -> None:
        if self.kind not in EPISODE_KINDS:
            raise ValueError(f"EpisodeSpec.kind must be one of {EPISODE_KINDS}, got {self.kind!r}")
        if not self.name:
            raise ValueError(f"EpisodeSpec.name must not be empty (path {self.path})")
        if not self.files:
            raise ValueError(f"EpisodeSpec.files must name at least one file (episode {self.name})")


class StereoSource(ABC):
    """A lazily streamed stereo recording.

    Attributes set by every implementation: ``spec`` (the :class:`EpisodeSpec`), ``fps`` (frames per
    second, > 0), ``image_size`` (width, height) of ONE eye in pixels, and ``warnings`` (human-readable
    notes about the input, e.g. unpaired MCAP frames or an assumed frame rate; never silent defaults).
    """

    spec: EpisodeSpec
    fps: float
    image_size: tuple[int, int]
    warnings: list[str]

    def __init__(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.warnings = []

    @abstractmethod
    def __len__(self) -> int:
        """Exact number of stereo frames ``frames()`` yields."""

    @abstractmethod
    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        """Yield frames ``start <= index < stop`` (already clipped to ``[0, len]``), in order."""

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[StereoFrame]:
        """Stream frames ``start <= index < stop`` lazily (``stop=None``: to the end).

        Every call returns a fresh generator that opens its own file handles, so a source can be iterated
        many times, and concurrently. Negative or out-of-range bounds are clipped like ``range`` slices of
        ``range(len(self))``. Raises :class:`~flowkit.errors.InputError` during iteration when a file turns
        out truncated or corrupt.
        """
        begin, end, _ = slice(start, stop).indices(len(self))
        if begin >= end:
            return
        yield from self._iter_frames(begin, end)

    def fingerprint(self) -> str:
        """Stable sha256 hex digest of the recording, for cache keys.

        Hashes the kind, each frame file's name (relative to the episode), its size and its head and tail
        bytes, plus :meth:`_fingerprint_extra` (options that change which frames are produced). It does not
        depend on where the episode lives or on file modification times, and it changes when any frame
        file's name, size or head/tail bytes change.
        """
        digest = hashlib.sha256()
        digest.update(f"flowkit.io/1|{self.spec.kind}|".encode())
        chunk = (
            _FINGERPRINT_BYTES_FEW
            if len(self.spec.files) <= _FINGERPRINT_MANY_FILES
            else _FINGERPRINT_BYTES_MANY
        )
        base = self.spec.path if self.spec.path.is_dir() else self.spec.path.parent
        for path in self.spec.files:
            try:
                rel = path.relative_to(base).as_posix()
            except ValueError:
                rel = path.name
            size = path.stat().st_size
            digest.update(f"{rel}|{size}|".encode())
            with path.open("rb") as fh:
                digest.update(fh.read(chunk))
                if size > chunk:
                    fh.seek(max(chunk, size - chunk))
                    digest.update(fh.read(chunk))
        digest.update(self._fingerprint_extra().encode())
        return digest.hexdigest()

    def _fingerprint_extra(self) -> str:
        """Options (besides the files) that change the frames; mixed into :meth:`fingerprint`."""
        return ""

    def calibration_path(self) -> Path | None:
        """The calibration file next to the recording, else None.

        Looked up in the episode folder (or, for a single-file episode, the folder holding the file):
        ``calibration.json``, ``calib.json``, ``calibration.yaml/.yml/.xml``, ``calib.yaml/.yml/.xml``,
        ``stereo.yaml``; failing those, a ROS ``camera_info`` pair ``left.yaml`` + ``right.yaml`` or
        ``camera_info_left.yaml`` + ``camera_info_right.yaml``, for which the *left* file is returned (see
        :func:`flowkit.io.paths.camera_info_pair_partner`). MCAP episodes may also carry calibration as
        CameraInfo topics, read with :func:`flowkit.io.mcap.read_camera_infos`.
        """
        return find_calibration(self.spec.path)

    def embedded_calibration(self) -> StereoCalibration | None:
        """The calibration the recording itself carries (ROS ``CameraInfo`` topics), else None.

        Recordings with topics (MCAP, ROS bags) override this and raise
        :class:`~flowkit.errors.InputError` when they hold no ``CameraInfo``.
        """
        return None

    def prompts_path(self) -> Path | None:
        """``prompts.json`` next to the recording (same folder rule as :meth:`calibration_path`), else None."""
        return find_prompts(self.spec.path)

    def __repr__(self) -> str:
        w, h = self.image_size
        return (
            f"{type(self).__name__}(name={self.spec.name!r}, kind={self.spec.kind!r}, frames={len(self)}, "
            f"fps={self.fps:.3f}, image_size={w}x{h})"
        )


SourceFactory = Callable[..., StereoSource]
_SOURCES: dict[str, SourceFactory] = {}


class TruncatedSource(StereoSource):
    """The first ``num_frames`` frames of another source (an episode that ends early, e.g. at a scene cut).

    Everything else (spec, fps, image size, calibration and prompts lookup, warnings, stamp pairing) is the
    wrapped source's; the fingerprint adds the frame count, so cache keys differ from the whole recording's.
    """

    def __init__(self, source: StereoSource, num_frames: int) -> None:
        if not 1 <= num_frames <= len(source):
            raise ValueError(f"TruncatedSource: num_frames must be in [1, {len(source)}], got {num_frames}")
        self._inner = source
        self._stop = int(num_frames)
        self.spec, self.fps, self.image_size, self.warnings = source.spec, source.fps, source.image_size, source.warnings

    def __len__(self) -> int:
        return self._stop

    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        yield from self._inner.frames(start, min(stop, self._stop))

    def fingerprint(self) -> str:
        return hashlib.sha256(f"{self._inner.fingerprint()}|first {self._stop} frames".encode()).hexdigest()

    def calibration_path(self) -> Path | None:
        return self._inner.calibration_path()

    def embedded_calibration(self) -> StereoCalibration | None:
        return self._inner.embedded_calibration()

    def prompts_path(self) -> Path | None:
        return self._inner.prompts_path()

    def __getattr__(self, name: str) -> Any:  # source-specific attributes (stamp_offset_s, topics, ...)
        if name == "_inner":
            raise AttributeError(name)
        return getattr(self._inner, name)


def register_source(kind: str) -> Callable[[SourceFactory], SourceFactory]:
    """Class decorator: register the :class:`StereoSource` that opens episodes of ``kind``.

    The factory is called as ``factory(spec, **options)``. Registering a kind twice raises.
    """
    if kind not in EPISODE_KINDS:
        raise ValueError(f"unknown episode kind {kind!r}; known: {EPISODE_KINDS}")

    def decorate(factory: SourceFactory) -> SourceFactory:
        if kind in _SOURCES and _SOURCES[kind] is not factory:
            raise ValueError(f"episode kind {kind!r} is already registered by {_SOURCES[kind]!r}")
        _SOURCES[kind] = factory
        return factory

    return decorate


def source_factory(kind: str) -> SourceFactory:
    """The factory registered for ``kind`` (built-in sources are imported on first use)."""
    # Importing the source modules registers them (kept lazy so `import flowkit.io` stays light).
    import flowkit.io.frames
    import flowkit.io.mcap
    import flowkit.io.rosbag
    import flowkit.io.video  # noqa: F401

    try:
        return _SOURCES[kind]
    except KeyError:
        raise ValueError(
            f"no source registered for episode kind {kind!r}; known: {sorted(_SOURCES)}"
        ) from None


__all__ = ["EPISODE_KINDS", "EpisodeSpec", "StereoFrame", "StereoSource", "TruncatedSource", "register_source",
           "source_factory"]
