"""Writers for the non-MCAP recording forms (tests, examples and the simulator use them).

``write_video`` encodes RGB frames with PyAV; ``write_video_pair``, ``write_sbs_video`` and
``write_frame_dirs`` lay out whole stereo episodes in the forms :func:`flowkit.io.discover_episodes`
accepts. MCAP recordings are written by :func:`flowkit.io.mcap.write_stereo_mcap`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import av
import cv2
import numpy as np

from flowkit.io.paths import FPS_NAME
from flowkit.io.video import fps_fraction

# Codecs tried in order when none is named; yuv420p needs even frame sizes.
_DEFAULT_CODECS = ("libx264", "h264", "mpeg4")


def _pick_codec(codec: str | None) -> str:
    if codec is not None:
        return codec
    for name in _DEFAULT_CODECS:
        try:
            av.codec.Codec(name, "w")
            return name
        except (av.error.FFmpegError, ValueError):  # UnknownCodecError is a ValueError
            continue
    raise RuntimeError(f"PyAV has none of the encoders {_DEFAULT_CODECS}; install an FFmpeg build with one")


def write_video(
    path: Path,
    frames_rgb: Iterable[np.ndarray],
    fps: float,
    *,
    codec: str | None = None,
    pix_fmt: str = "yuv420p",
    crf: int | None = 18,
    container_options: dict[str, str] | None = None,
) -> int:
    """Encode (H, W, 3) uint8 RGB frames to ``path`` and return the number written.

    ``codec``: an FFmpeg encoder (default: h264 via libx264, else mpeg4); use ``"ffv1"`` with
    ``pix_fmt="bgr0"`` or ``"png"`` with ``pix_fmt="rgb24"`` in ``.mkv`` for lossless or odd-sized frames.
    ``crf`` applies to x264 only. ``container_options`` go to the muxer (e.g. ``{"movflags": "+faststart"}``).
    The file is written to a temporary name and renamed when complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    name = _pick_codec(codec)
    count = 0
    try:
        with av.open(str(tmp), mode="w", options=container_options or {}) as container:
            stream = container.add_stream(name, rate=fps_fraction(fps))
            stream.pix_fmt = pix_fmt
            if name == "libx264" and crf is not None:
                stream.options = {"crf": str(crf)}
            for rgb in frames_rgb:
                rgb = np.ascontiguousarray(rgb)
                if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                    raise ValueError(
                        f"frame {count} must be (H, W, 3) uint8 RGB, got {rgb.dtype} {rgb.shape}"
                    )
                if count == 0:
                    stream.width, stream.height = rgb.shape[1], rgb.shape[0]
                elif (rgb.shape[1], rgb.shape[0]) != (stream.width, stream.height):
                    raise ValueError(
                        f"frame {count} is {rgb.shape[1]}x{rgb.shape[0]}, earlier frames "
                        f"{stream.width}x{stream.height}"
                    )
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                container.mux(stream.encode(frame))
                count += 1
            if count == 0:
                raise ValueError(f"{path}: no frames to write")
            container.mux(stream.encode(None))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return count


def write_video_pair(
    episode_dir: Path,
    left: Sequence[np.ndarray],
    right: Sequence[np.ndarray],
    fps: float,
    *,
    suffix: str = ".mp4",
    **video_options,
) -> tuple[Path, Path]:
    """Write ``left<suffix>`` and ``right<suffix>`` into ``episode_dir``; returns their paths."""
    episode_dir = Path(episode_dir)
    paths = (episode_dir / f"left{suffix}", episode_dir / f"right{suffix}")
    write_video(paths[0], left, fps, **video_options)
    write_video(paths[1], right, fps, **video_options)
    return paths


def write_sbs_video(
    path: Path, left: Iterable[np.ndarray], right: Iterable[np.ndarray], fps: float, **video_options
) -> int:
    """Write one side-by-side video whose frames are ``[left | right]``; returns the frame count."""
    return write_video(
        path,
        (np.concatenate([lf, rf], axis=1) for lf, rf in zip(left, right, strict=True)),
        fps,
        **video_options,
    )


def write_frame_dir(
    directory: Path, frames_rgb: Iterable[np.ndarray], *, pattern: str = "frame_{:d}.png"
) -> list[Path]:
    """Write (H, W, 3) uint8 RGB frames as images named ``pattern.format(index)``; returns the paths.

    The extension of ``pattern`` picks the format (``.png`` lossless, ``.jpg`` lossy).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, rgb in enumerate(frames_rgb):
        path = directory / pattern.format(index)
        ok, buf = cv2.imencode(path.suffix, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"{path}: OpenCV could not encode the frame as {path.suffix}")
        buf.tofile(str(path))
        paths.append(path)
    return paths


def write_frame_dirs(
    episode_dir: Path,
    left: Iterable[np.ndarray],
    right: Iterable[np.ndarray],
    *,
    fps: float | None = None,
    pattern: str = "frame_{:d}.png",
) -> tuple[list[Path], list[Path]]:
    """Write ``episode_dir/left/`` and ``episode_dir/right/`` frame folders (and ``fps.txt`` when given)."""
    episode_dir = Path(episode_dir)
    lefts = write_frame_dir(episode_dir / "left", left, pattern=pattern)
    rights = write_frame_dir(episode_dir / "right", right, pattern=pattern)
    if fps is not None:
        (episode_dir / FPS_NAME).write_text(f"{fps!r}\n")
    return lefts, rights
