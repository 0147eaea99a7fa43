"""Stage ``rectify: opencv``: the rectified stereo geometry, and optionally the rectified frames.

The runner computes the rectification once per calibration (``cv2.stereoRectify`` and remap maps, see
:func:`flowkit.calib.rectify.compute_rectification`) and streams rectified frames to every stage that
reads ``"frames"``. This stage records the rectified intrinsics, baseline and Q matrix with the outputs.

Frames are re-decoded and remapped on demand by default rather than cached: on this project's 2-core
reference machine decode + remap of a 640x480 pair costs less than reading 1.8 MB of cached pixels per
frame back from disk once the page cache is cold, and caching costs 1.8 MB per frame (33 GB for ten
minutes at 30 fps). ``cache_frames: true`` keeps them (see docs/benchmarks.md for the measurement).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput


@dataclass(frozen=True, kw_only=True)
class RectifyConfig(StageConfig):
    alpha: float = 0.0
    """cv2.stereoRectify free scaling: 0 keeps only valid pixels, 1 keeps every source pixel."""
    cache_frames: bool = False
    """Store the rectified frames in the cache instead of re-decoding them for each later stage."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0 and self.alpha != -1.0:
            raise ConfigError(f"rectify.alpha must be in [0, 1] (or -1 for OpenCV's default), got {self.alpha}")


@register_stage
class RectifyStage(FrameStage):
    """Rectified geometry (K_rect, baseline, Q, R1, R2, P1, P2, T_world_rect); frames when cached."""

    name = "rectify"
    impl = "opencv"
    version = "1"
    config_cls = RectifyConfig
    inputs = ("frames",)
    outputs = ("K_rect", "Q", "R1", "R2", "P1", "P2", "T_world_rect", "baseline_m")

    def reads_frames(self) -> bool:
        # Without frame caching nothing per-frame is written: skip decoding entirely.
        return self.config.cache_frames

    def process_frames(self, ctx, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        for frame in frames:
            if self.config.cache_frames:
                yield {"left": frame["left"], "right": frame["right"]}
            else:
                yield {}

    def finalize(self, ctx) -> tuple[Arrays, StageOutput]:
        r = ctx.rect
        arrays = {
            "K_rect": np.asarray(r.K_rect, np.float64),
            "Q": np.asarray(r.Q, np.float64),
            "R1": np.asarray(r.R1, np.float64),
            "R2": np.asarray(r.R2, np.float64),
            "P1": np.asarray(r.P1, np.float64),
            "P2": np.asarray(r.P2, np.float64),
            "T_world_rect": np.asarray(r.T_world_rect, np.float64),
            "baseline_m": np.asarray([r.baseline_m], np.float64),
        }
        return arrays, StageOutput(meta={"image_size": list(r.image_size), "alpha": self.config.alpha,
                                         "cache_frames": self.config.cache_frames})
