"""Scene cuts in a recording: where the left image changes abruptly from one frame to the next.

A recording that cuts to another scene (an edited video, a paused and restarted endoscope, two recordings
concatenated) must not have its frame-0 queries "re-acquired" on unrelated images: extraction ends the
episode at the first cut, with a warning (``flowkit extract --scene-cuts end``, the default; see
:func:`flowkit.etl.runner.run_episode`).

Each left frame is reduced to a small blurred grey thumbnail and a hue-saturation histogram. A cut at ``t`` is
a frame whose thumbnail correlates with frame ``t - 1``'s below ``min_correlation`` (zero-mean normalised
cross-correlation) or whose histogram is further than ``max_histogram_distance`` (Bhattacharyya) from it.
Camera and tissue motion between consecutive frames moves a thumbnail by a fraction of its pixels and keeps the
colours, so both stay high; a different scene changes the texture (the correlation drops) or the colours.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

THUMBNAIL_PX = (32, 24)
"""(width, height) of the grey thumbnails compared."""


@dataclass(frozen=True)
class SceneCut:
    """A cut between frames ``frame - 1`` and ``frame``, with the two measures that saw it."""

    frame: int
    correlation: float
    histogram_distance: float


def _signature(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    small = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), THUMBNAIL_PX, interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small.astype(np.float32), (3, 3), 0).ravel()
    small -= small.mean()
    hsv = cv2.cvtColor(cv2.resize(rgb, (64, 48), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, [16, 8], [0, 180, 0, 256])
    cv2.normalize(hist, hist, 1.0, 0.0, cv2.NORM_L1)
    return small, hist


def scene_cuts(left_frames: Iterable[np.ndarray], *, min_correlation: float = 0.3,
               max_histogram_distance: float = 0.5) -> list[SceneCut]:
    """Every scene cut in a stream of (H, W, 3) uint8 RGB left images, in order (see the module docstring)."""
    cuts: list[SceneCut] = []
    prev = None
    for t, rgb in enumerate(left_frames):
        sig = _signature(np.asarray(rgb))
        if prev is not None:
            a, b = prev[0], sig[0]
            denom = float(np.linalg.norm(a) * np.linalg.norm(b))
            corr = float(a @ b / denom) if denom > 1e-6 else 1.0  # two flat images: no texture to compare
            dist = float(cv2.compareHist(prev[1], sig[1], cv2.HISTCMP_BHATTACHARYYA))
            if corr < min_correlation or dist > max_histogram_distance:
                cuts.append(SceneCut(frame=t, correlation=corr, histogram_distance=dist))
        prev = sig
    return cuts
