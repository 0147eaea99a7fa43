"""Stage ``disparity: sgbm``: OpenCV semi-global block matching on the rectified pair.

Output per frame, in the left rectified image: ``disparity_px`` (H, W) float32, sub-pixel (SGBM's 1/16 px
fixed point), NaN where invalid; ``valid`` (H, W) bool. Validity combines SGBM's uniqueness test, its
internal left-right consistency check (``disp12MaxDiff``), speckle filtering (``speckleWindowSize`` /
``speckleRange``), and optionally an explicit left-right check against a right-view disparity map.

When the pipeline has a ``masks`` stage, its per-frame ``roi`` (x0, y0, x1, y1) restricts matching to the
objects' bounding box (plus the disparity search range to its left), the main speed lever; pixels outside
the ROI are invalid. Learned-stereo plugins (e.g. FoundationStereo) register as other ``disparity`` impls
with the same outputs.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclass(frozen=True, kw_only=True)
class SGBMConfig(StageConfig):
    min_disparity: int = 0
    """Smallest disparity searched, pixels."""
    num_disparities: int = 64
    """Search range, pixels; a positive multiple of 16. Must exceed fx * baseline / nearest depth."""
    block_size: int = 5
    """Matched block size, pixels (odd, 1..11)."""
    p1: int | None = None
    """Smoothness penalty for +-1 px disparity changes; default 8 * channels * block_size^2."""
    p2: int | None = None
    """Penalty for larger changes; default 32 * channels * block_size^2 (must exceed p1)."""
    uniqueness_ratio: int = 10
    """Best match must beat the second best by this percentage."""
    disp12_max_diff: int = 1
    """SGBM's internal left-right consistency tolerance, pixels; -1 disables."""
    speckle_window_size: int = 100
    """Largest connected blob (pixels) treated as a speckle and invalidated; 0 disables."""
    speckle_range: int = 2
    """Disparity variation within a connected component, pixels."""
    pre_filter_cap: int = 63
    """Clipping of the x-derivative prefilter."""
    mode: str = "sgbm_3way"
    """OpenCV mode: sgbm, hh, sgbm_3way (fast, default) or hh4."""
    color: bool = False
    """Match on RGB instead of grey (slower; grey is enough on textured tissue)."""
    lr_check_px: float | None = None
    """Explicit left-right check: also compute the right-view disparity and invalidate pixels whose two
    disparities differ by more than this (pixels). None relies on SGBM's internal check only."""
    use_roi: bool = True
    """Restrict matching to the masks stage's region of interest when the pipeline has one."""
    roi_margin_px: int = 16
    """Margin added around the region of interest, pixels."""

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ConfigError(f"disparity.num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0 or self.block_size > 11:
            raise ConfigError(f"disparity.block_size must be odd and in 1..11, got {self.block_size}")
        if self.mode not in _MODES:
            raise ConfigError(f"disparity.mode must be one of {sorted(_MODES)}, got {self.mode!r}")
        if self.p1 is not None and self.p2 is not None and self.p2 <= self.p1:
            raise ConfigError(f"disparity.p2 ({self.p2}) must exceed disparity.p1 ({self.p1})")
        if self.uniqueness_ratio < 0 or self.speckle_window_size < 0 or self.speckle_range < 0:
            raise ConfigError("disparity.uniqueness_ratio, speckle_window_size and speckle_range must be >= 0")
        if self.lr_check_px is not None and self.lr_check_px <= 0:
            raise ConfigError(f"disparity.lr_check_px must be positive or null, got {self.lr_check_px}")


def make_sgbm(cfg: SGBMConfig) -> cv2.StereoSGBM:
    """The configured OpenCV matcher."""
    ch = 3 if cfg.color else 1
    bs2 = cfg.block_size * cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=cfg.min_disparity,
        numDisparities=cfg.num_disparities,
        blockSize=cfg.block_size,
        P1=cfg.p1 if cfg.p1 is not None else 8 * ch * bs2,
        P2=cfg.p2 if cfg.p2 is not None else 32 * ch * bs2,
        disp12MaxDiff=cfg.disp12_max_diff,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window_size,
        speckleRange=cfg.speckle_range,
        mode=_MODES[cfg.mode],
    )


def compute_disparity(left: np.ndarray, right: np.ndarray, cfg: SGBMConfig, *,
                      matcher: cv2.StereoSGBM | None = None,
                      roi: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Disparity of a rectified pair.

    Args:
        left, right: (H, W, 3) uint8 RGB or (H, W) uint8, rectified.
        roi: optional (x0, y0, x1, y1) pixel box in the left image; matching runs on that box (widened
            to the left by the search range) and everything outside it is invalid.

    Returns:
        disparity_px: (H, W) float32, pixels, NaN where invalid; valid: (H, W) bool.
    """
    matcher = matcher if matcher is not None else make_sgbm(cfg)
    if not cfg.color:
        if left.ndim == 3:
            left = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
            right = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    h, w = left.shape[:2]
    out = np.full((h, w), np.nan, np.float32)
    x0, y0, x1, y1 = 0, 0, w, h
    if roi is not None:
        x0, y0, x1, y1 = (int(v) for v in roi)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 <= x0 or y1 <= y0:
            return out, np.zeros((h, w), bool)
    # Matching needs the search range (and the block) to the left of the box.
    pad = cfg.num_disparities + cfg.min_disparity + cfg.block_size
    cx0 = max(0, x0 - pad)
    cy0, cy1 = max(0, y0 - cfg.block_size), min(h, y1 + cfg.block_size)
    l_crop = np.ascontiguousarray(left[cy0:cy1, cx0:x1])
    r_crop = np.ascontiguousarray(right[cy0:cy1, cx0:x1])
    raw = matcher.compute(l_crop, r_crop)  # int16, 1/16 px
    disp = raw.astype(np.float32) / 16.0
    valid = raw > (cfg.min_disparity - 1) * 16
    if cfg.lr_check_px is not None:
        # Right-view disparity by matching the mirrored pair: d_R(x) = d_L'(W - 1 - x).
        raw_r = matcher.compute(np.ascontiguousarray(r_crop[:, ::-1]), np.ascontiguousarray(l_crop[:, ::-1]))[:, ::-1]
        disp_r = raw_r.astype(np.float32) / 16.0
        cols = np.arange(disp.shape[1], dtype=np.float32)[None, :]
        xr = np.round(cols - disp).astype(np.int64)
        inside = (xr >= 0) & (xr < disp.shape[1])
        rows = np.broadcast_to(np.arange(disp.shape[0])[:, None], disp.shape)
        d_r = np.where(inside, disp_r[rows, np.clip(xr, 0, disp.shape[1] - 1)], np.nan)
        valid &= inside & (raw_r[rows, np.clip(xr, 0, disp.shape[1] - 1)] > (cfg.min_disparity - 1) * 16)
        valid &= np.abs(disp - d_r) <= cfg.lr_check_px
    disp[~valid] = np.nan
    # Copy the box (not the left padding, whose leftmost columns SGBM cannot match) into place.
    out[y0:y1, x0:x1] = disp[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0]
    valid_full = np.isfinite(out)
    return out, valid_full


@register_stage
class SGBMDisparityStage(FrameStage):
    """OpenCV StereoSGBM with left-right check, speckle filtering and sub-pixel output."""

    name = "disparity"
    impl = "sgbm"
    version = "1"
    config_cls = SGBMConfig
    inputs = ("frames",)
    optional_inputs = ("masks",)
    outputs = ("disparity_px", "valid")

    def process_frames(self, ctx, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        matcher = make_sgbm(self.config)
        for frame in frames:
            roi = None
            if self.config.use_roi and "masks.roi" in frame:
                x0, y0, x1, y1 = (int(v) for v in frame["masks.roi"])
                m = self.config.roi_margin_px
                roi = (x0 - m, y0 - m, x1 + m, y1 + m)
            disp, valid = compute_disparity(frame["left"], frame["right"], self.config, matcher=matcher, roi=roi)
            yield {"disparity_px": disp, "valid": valid}
