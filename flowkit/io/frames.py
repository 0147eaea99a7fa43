"""Frame-folder stereo source: ``left/`` and ``right/`` folders of PNG or JPEG images.

Images are paired by their position in natural sort order (``frame2`` < ``frame10``), so both folders must
hold the same number of images. The frame rate comes from the ``fps`` option, else from ``fps.txt`` in the
episode folder; without either, 30 fps is assumed and a warning says so. Timestamps are ``index / fps``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from flowkit.errors import InputError
from flowkit.io.paths import FPS_NAME, IMAGE_SUFFIXES, is_image, natural_sorted
from flowkit.io.source import EpisodeSpec, StereoFrame, StereoSource, register_source

DEFAULT_FPS = 30.0
MAX_FPS = 10000.0
"""Highest frame rate ``fps.txt`` may give (high-speed cameras reach a few thousand; more is a typo)."""


def list_frame_images(folder: Path) -> list[Path]:
    """The frame images (``IMAGE_SUFFIXES``) directly in ``folder``, naturally sorted."""
    if not folder.is_dir():
        raise InputError(
            f"{folder}: frame folder not found; an episode of frames needs left/ and right/ folders"
        )
    return natural_sorted([p for p in folder.iterdir() if is_image(p)])


def read_rgb_image(path: Path) -> np.ndarray:
    """Decode one PNG/JPEG file to (H, W, 3) uint8 RGB (grey and 16-bit images are converted).

    Raises :class:`InputError` naming the file when it is missing or cannot be decoded.
    """
    if not path.is_file():
        raise InputError(f"{path}: frame image not found; every frame of the episode must exist")
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read image ({exc}); check the file's permissions") from exc
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if bgr is None:
        raise InputError(
            f"{path}: cannot decode image (corrupt or not {'/'.join(IMAGE_SUFFIXES)}); "
            f"re-export or remove this frame from both left/ and right/"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_fps_file(path: Path) -> float:
    """The frame rate written in ``path`` (one positive number); InputError when malformed."""
    try:
        text = path.read_text(encoding="utf-8").strip()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file; write the frame rate as one number, e.g. 30") from None
    try:
        fps = float(text)
    except ValueError:
        raise InputError(
            f"{path}: expected one number (frames per second), got {text[:40]!r}; fix the file"
        ) from None
    if not math.isfinite(fps) or fps <= 0 or fps > MAX_FPS:
        raise InputError(f"{path}: frame rate must be a positive number up to {MAX_FPS:g}, got {fps}; fix the file")
    return fps


@register_source("frame_dirs")
class FrameDirSource(StereoSource):
    """Stereo frames stored as images in ``<episode>/left/`` and ``<episode>/right/``.

    ``spec.files`` lists every left image, then every right image, each naturally sorted.
    """

    def __init__(self, spec: EpisodeSpec, *, fps: float | None = None, **_options) -> None:
        super().__init__(spec)
        self._left = list_frame_images(spec.path / "left")
        self._right = list_frame_images(spec.path / "right")
        if not self._left or not self._right:
            empty = spec.path / ("left" if not self._left else "right")
            raise InputError(
                f"{empty}: folder holds no {'/'.join(IMAGE_SUFFIXES)} images; add the frames or "
                f"remove the episode"
            )
        if len(self._left) != len(self._right):
            raise InputError(
                f"left and right frame folders hold different numbers of images: {spec.path / 'left'} has "
                f"{len(self._left)}, {spec.path / 'right'} has {len(self._right)}; every frame needs both eyes"
            )
        first_left = read_rgb_image(self._left[0])
        first_right = read_rgb_image(self._right[0])
        if first_left.shape != first_right.shape:
            raise InputError(
                f"frame size mismatch: {self._left[0]} is {first_left.shape[1]}x{first_left.shape[0]} but "
                f"{self._right[0]} is {first_right.shape[1]}x{first_right.shape[0]}; both eyes must have the "
                f"same resolution"
            )
        self.image_size = (int(first_left.shape[1]), int(first_left.shape[0]))
        fps_file = spec.path / FPS_NAME
        if fps is not None:
            if not math.isfinite(fps) or fps <= 0:
                raise InputError(f"{spec.path}: fps option must be a positive number, got {fps}")
            self.fps = float(fps)
        elif fps_file.is_file():
            self.fps = read_fps_file(fps_file)
        else:
            self.fps = DEFAULT_FPS
            self.warnings.append(
                f"{spec.path}: no frame rate given; assuming {DEFAULT_FPS:g} fps (write the rate into "
                f"{fps_file} or pass fps=...)"
            )

    def __len__(self) -> int:
        return len(self._left)

    def _iter_frames(self, start: int, stop: int) -> Iterator[StereoFrame]:
        width, height = self.image_size
        for index in range(start, stop):
            pair = []
            for path in (self._left[index], self._right[index]):
                rgb = read_rgb_image(path)
                if rgb.shape[:2] != (height, width):
                    raise InputError(
                        f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]} but the episode's frames are "
                        f"{width}x{height}; all frames must have the same size"
                    )
                pair.append(rgb)
            yield StereoFrame(index=index, stamp_s=index / self.fps, left=pair[0], right=pair[1])
