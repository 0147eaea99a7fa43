"""Video-file stereo sources: a left/right pair of videos, or one side-by-side (SBS) video.

Videos are decoded with PyAV (any codec FFmpeg reads). Frame counts are exact: ``stream.frames`` is used
where the container's index is reliable (MP4/MOV sample tables), otherwise packets are counted by
demuxing (no decoding). A cheap tail check at open time catches most truncated files; decoding always
verifies that every frame the container announced arrives.

Timestamps are ``index / fps`` (LeRobot's convention), with ``fps`` from the stream's average rate.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from flowkit.errors import InputError
from flowkit.io.source import EpisodeSpec, StereoFrame, StereoSource, register_source

# Errors PyAV raises for unreadable, corrupt or truncated media.
_AV_ERRORS: tuple[type[BaseException], ...] = (av.error.FFmpegError, OSError, EOFError)
# Containers whose demuxer knows the exact frame count from an index (sample tables).
_INDEXED_FORMATS = ("mov", "mp4", "m4a", "3gp", "3g2", "mj2")
# Containers that store presentation timestamps, so frames can be found by pts after a seek. AVI does not
# (FFmpeg guesses pts there and B-frames come out mislabelled), so AVI is always decoded from the start.
_PTS_FORMATS = _INDEXED_FORMATS + ("matroska", "webm")
_FIX = "re-export the recording, or replace the damaged file"


@dataclass(frozen=True, kw_only=True)
class VideoInfo:
    """What :func:`probe_video` learned about one video file without decoding it.

    ``n_frames``: exact frame count. ``fps``: average frame rate. ``width``/``height``: pixels.
    ``seek_by_pts``: whether the container's timestamps are trusted to seek to a frame index.
    """

    path: Path
    n_frames: int
    fps: float
    width: int
    height: int
    codec: str
    seek_by_pts: bool


def _av_message(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def probe_video(path: Path) -> VideoInfo:
    """Open ``path``, count its frames exactly and check it cheaply for truncation.

    Raises :class:`InputError` naming the file when it cannot be opened, has no video stream, has no frame
    rate, holds no frames, or is evidently truncated (fewer frames than its container announces).
    """
    if not path.is_file():
        raise InputError(f"{path}: video file not found; check the path")
    try:
        container = av.open(str(path))
    except _AV_ERRORS as exc:
        raise InputError(
            f"{path}: cannot open video ({_av_message(exc)}); the file is corrupt, truncated or not a video; {_FIX}"
        ) from exc
    with container:
        if not container.streams.video:
            raise InputError(f"{path}: file has no video stream; pass a video file (.mp4/.avi/.mkv/.mov)")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if not rate or float(rate) <= 0:
            raise InputError(
                f"{path}: video stream has no frame rate; re-encode it with a constant frame rate"
            )
        fps = float(rate)
        width, height = int(stream.codec_context.width), int(stream.codec_context.height)
        if width <= 0 or height <= 0:
            raise InputError(f"{path}: video stream has no frame size ({width}x{height}); {_FIX}")
        fmt_names = set((container.format.name or "").split(","))
        declared = int(stream.frames or 0)
        if declared > 0 and fmt_names & set(_INDEXED_FORMATS):
            n_frames = declared
            _check_indexed_tail(container, stream, path, n_frames)
        else:
            n_frames = _count_packets(container, stream, path)
            expected = _expected_from_duration(container, stream, fps)
            if declared > 0 and n_frames < declared:
                raise InputError(
                    f"{path}: container announces {declared} frames but only {n_frames} can be read; "
                    f"the file is truncated; {_FIX}"
                )
            if expected is not None and n_frames < 0.95 * expected - 2:
                raise InputError(
                    f"{path}: container duration implies ~{expected:.0f} frames but only {n_frames} can be "
                    f"read; the file is truncated; {_FIX}"
                )
        if n_frames <= 0:
            raise InputError(f"{path}: video holds no frames; {_FIX}")
        return VideoInfo(
            path=path,
            n_frames=n_frames,
            fps=fps,
            width=width,
            height=height,
            codec=stream.codec_context.name,
            seek_by_pts=bool(fmt_names & set(_PTS_FORMATS)),
        )


def _count_packets(container, stream, path: Path) -> int:
    """Number of non-empty packets of ``stream``, by demuxing only (one packet = one frame for video)."""
    count = 0
    try:
        for packet in container.demux(stream):
            if getattr(packet, "is_corrupt", False):
                raise InputError(
                    f"{path}: packet {count} is cut short; the file is truncated or corrupt; {_FIX}"
                )
            if packet.size > 0:
                count += 1
    except _AV_ERRORS as exc:
        raise InputError(
            f"{path}: demuxing failed after {count} frames ({_av_message(exc)}); the file is "
            f"truncated or corrupt; {_FIX}"
        ) from exc
    return count


def _expected_from_duration(container, stream, fps: float) -> float | None:
    """Frames implied by the container-level duration, when one is recorded; else None."""
    if stream.duration is not None and stream.time_base is not None and stream.duration > 0:
        return float(stream.duration * stream.time_base) * fps
    if container.duration is not None and container.duration > 0:
        return container.duration / av.time_base * fps
    return None


def _check_indexed_tail(container, stream, path: Path, n_frames: int) -> None:
    """Cheap truncation check for indexed containers: the last announced packets must be readable.

    Seeks to the last keyframe before the end and demuxes to EOF. A cut file shows up as a packet that
    FFmpeg flags corrupt (short read) or that runs past the end of the file, as no packet at all, or as a
    last presentation time far (over ``max(3 frames, 1 s)``) before the announced one; the slack keeps a
    long last frame of a variable-rate video from being mistaken for truncation.
    """
    if stream.duration is None or stream.time_base is None or stream.duration <= 0:
        return
    file_size = path.stat().st_size
    start = stream.start_time or 0
    ticks_per_s = 1.0 / float(stream.time_base)
    frame_ticks = ticks_per_s / float(stream.average_rate or stream.guessed_rate)
    last_pts_expected = start + stream.duration - frame_ticks
    last_pts = None
    cut = False
    try:
        container.seek(int(last_pts_expected), stream=stream, backward=True, any_frame=False)
        for packet in container.demux(stream):
            if packet.size <= 0 or packet.pts is None:
                continue
            past_eof = packet.pos is not None and packet.pos >= 0 and packet.pos + packet.size > file_size
            if getattr(packet, "is_corrupt", False) or past_eof:
                cut = True
                break
            last_pts = packet.pts if last_pts is None else max(last_pts, packet.pts)
    except _AV_ERRORS as exc:
        raise InputError(
            f"{path}: the end of the video cannot be read ({_av_message(exc)}); the file is truncated; {_FIX}"
        ) from exc
    slack = max(3 * frame_ticks, ticks_per_s)
    if cut or last_pts is None or last_pts < last_pts_expected - slack:
        raise InputError(
            f"{path}: container announces {n_frames} frames but its last frames are missing or cut; the file "
            f"is truncated; {_FIX}"
        )


class VideoReader:
    """Lazy RGB frame reader for one video file; every :meth:`iter_rgb` call opens its own container."""

    def __init__(self, info: VideoInfo) -> None:
        self.info = info
        self._pts_index: list[int] | None = None

    @classmethod
    def open(cls, path: Path) -> VideoReader:
        """Probe ``path`` (see :func:`probe_video`) and return a reader for it."""
        return cls(probe_video(path))

    def iter_rgb(self, start: int, stop: int) -> Iterator[np.ndarray]:
        """Yield frames ``start <= i < stop`` as (H, W, 3) uint8 RGB; InputError when a frame is missing."""
        if start > 0 and self.info.seek_by_pts:
            fast = self._iter_seek(start, stop)
            first = next(fast, None)
            if first is not None:
                yield first
                yield from fast
                return
        yield from self._iter_sequential(start, stop)

    def _iter_sequential(self, start: int, stop: int) -> Iterator[np.ndarray]:
        path = self.info.path
        index = 0
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for frame in container.decode(stream):
                    if index >= start:
                        yield frame.to_ndarray(format="rgb24")
                    index += 1
                    if index >= stop:
                        return
        except _AV_ERRORS as exc:
            raise InputError(
                f"{path}: decoding failed at frame {index} of {self.info.n_frames} "
                f"({_av_message(exc)}); the file is truncated or corrupt; {_FIX}"
            ) from exc
        raise InputError(
            f"{path}: container announces {self.info.n_frames} frames but decoding yields only "
            f"{index}; the file is truncated or corrupt; {_FIX}"
        )

    def _presentation_pts(self) -> list[int] | None:
        """Sorted packet pts (presentation order), or None when they cannot index frames exactly."""
        if self._pts_index is None:
            pts: list[int] = []
            try:
                with av.open(str(self.info.path)) as container:
                    for packet in container.demux(container.streams.video[0]):
                        if packet.size > 0:
                            if packet.pts is None:
                                pts = []
                                break
                            pts.append(int(packet.pts))
            except _AV_ERRORS:
                pts = []
            pts.sort()
            ok = len(pts) == self.info.n_frames and len(set(pts)) == len(pts)
            self._pts_index = pts if ok else []
        return self._pts_index or None

    def _iter_seek(self, start: int, stop: int) -> Iterator[np.ndarray]:
        """Seek to the keyframe before ``start`` and map decoded frames to indices by pts.

        Yields nothing (so that the caller falls back to sequential decoding) when frames cannot be mapped.
        """
        pts_index = self._presentation_pts()
        if pts_index is None:
            return
        path = self.info.path
        expected = start
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                container.seek(pts_index[start], stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):
                    if frame.pts is None:
                        if expected == start:
                            return
                        raise InputError(f"{path}: frame {expected} has no timestamp after seeking; {_FIX}")
                    i = bisect.bisect_left(pts_index, frame.pts)
                    if i >= len(pts_index) or pts_index[i] != frame.pts:
                        if expected == start:
                            return
                        raise InputError(
                            f"{path}: frame with pts {frame.pts} is not in the stream index; {_FIX}"
                        )
                    if i < expected:
                        continue
                    if i > expected:
                        if expected == start:
                            return  # seek landed after start: fall back to decoding from the beginning
                        raise InputError(
                            f"{path}: frame {expected} is missing (next decoded frame is {i}); {_FIX}"
                        )
                    yield frame.to_ndarray(format="rgb24")
                    expected += 1
                    if expected >= stop:
                        return
        except _AV_ERRORS as exc:
            raise InputError(
                f"{path}: decoding failed at frame {expected} of {self.info.n_frames} "
                f"({_av_message(exc)}); the file is truncated or corrupt; {_FIX}"
            ) from exc
        raise InputError(
            f"{path}: container announces {self.info.n_frames} frames but decoding stops at "
            f"frame {expected}; the file is truncated or corrupt; {_FIX}"
        )


@register_source("video_pair")
class VideoPairSource(StereoSource):
    """Two video files, left and right, with the same frame count and frame size.

    ``spec.files`` is ``(left_video, right_video)``.
    """

    def __init__(self, spec: EpisodeSpec, **_options) -> None:
        super().__init__(spec)
        if len(spec.files) != 2:
            raise InputError(
                f"{spec.path}: a video_pair episode needs exactly two files (left, right), got "
                f"{[str(f) for f in spec.files]}"
            )
        self._left = VideoReader.open(spec.files[0])
        self._right = VideoReader.open(spec.files[1])
        li, ri = self._left.info, self._right.info
        if li.n_frames != ri.n_frames:
            raise InputError(
                f"left and right videos have different frame counts: {li.path} has {li.n_frames}, {ri.path} "
                f"has {ri.n_frames}; trim them to the same frames or re-export the pair"
            )
        if (li.width, li.height) != (ri.width, ri.height):
            raise InputError(
                f"left and right videos have different frame sizes: {li.path} is {li.width}x{li.height}, "
                f"{ri.path} is {ri.width}x{ri.height}; both eyes must have the same resolution"
            )
        if abs(li.fps - ri.fps) > 1e-3 * li.fps:
            self.warnings.append(
                f"{ri.path}: frame rate {ri.fps:.3f} differs from left {li.fps:.3f}; using the left rate"
            )
        self.fps = li.fps
        self.image_size = (li.width, li.height)

    def __len__(self) -> int:
        return self._left.info.n_frames

    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        lefts = self._left.iter_rgb(start, stop)
        rights = self._right.iter_rgb(start, stop)
        try:
            for index, (left, right) in enumerate(zip(lefts, rights, strict=True), start=start):
                yield StereoFrame(index=index, stamp_s=index / self.fps, left=left, right=right)
        finally:
            lefts.close()
            rights.close()


@register_source("sbs")
class SideBySideSource(StereoSource):
    """One side-by-side stereo video: the left eye is the left half of each frame, the right eye the right.

    ``spec.files`` is ``(video,)``. The full frame width must be even.
    """

    def __init__(self, spec: EpisodeSpec, **_options) -> None:
        super().__init__(spec)
        if len(spec.files) != 1:
            raise InputError(
                f"{spec.path}: an sbs episode needs exactly one video file, got "
                f"{[str(f) for f in spec.files]}"
            )
        self._video = VideoReader.open(spec.files[0])
        info = self._video.info
        if info.width % 2:
            raise InputError(
                f"{info.path}: side-by-side video is {info.width}x{info.height}, an odd width cannot be split "
                f"into left and right halves; if it is not side-by-side, store it as left/right videos "
                f"(left.mp4 + right.mp4) instead"
            )
        self.fps = info.fps
        self.image_size = (info.width // 2, info.height)

    def __len__(self) -> int:
        return self._video.info.n_frames

    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        half = self.image_size[0]
        frames = self._video.iter_rgb(start, stop)
        try:
            for index, rgb in enumerate(frames, start=start):
                left = np.ascontiguousarray(rgb[:, :half])
                right = np.ascontiguousarray(rgb[:, half:])
                yield StereoFrame(index=index, stamp_s=index / self.fps, left=left, right=right)
        finally:
            frames.close()


def fps_fraction(fps: float) -> Fraction:
    """``fps`` as the exact Fraction PyAV wants (29.97 -> 30000/1001)."""
    return Fraction(fps).limit_denominator(1001)
