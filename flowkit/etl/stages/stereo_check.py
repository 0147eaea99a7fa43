"""Stage ``stereo_check: features``: does the calibration fit these images? (``--pipeline stereo``)

Per episode, from the rectified frames and the disparity and depth stages: the valid-disparity fraction,
depth percentiles (mm), and, on ``frames_checked`` evenly spread frames, what feature matches between the
rectified eyes say (:mod:`flowkit.calib.check`): the vertical residual of same-point matches (rows must
agree), the sparse disparity range, the share of negative disparities (swapped eyes), and the rotation and
translation-direction error of the relative pose pycolmap estimates from the matches alone. The figures
go to the stage's meta (``flowkit extract`` prints them as a table); anything implausible is a warning
that says what to fix. Output per frame: ``valid_fraction`` (float32), ``vertical_residual_px`` (float32,
median over the frame's matches, NaN on frames not checked).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput

DEPTH_SAMPLES_PER_FRAME = 4096
"""Valid depths drawn per frame (evenly strided) for the episode's depth percentiles."""


@dataclass(frozen=True, kw_only=True)
class StereoCheckConfig(StageConfig):
    frames_checked: int = 5
    """Frames (evenly spread, first and last included) whose rectified pair is feature-matched."""
    max_vertical_residual_px: float = 1.0
    """Warn when the median vertical residual of the matches exceeds this, pixels."""
    max_rotation_error_deg: float = 1.0
    """Warn when the relative pose estimated from the matches rotates more than this, degrees."""
    max_translation_direction_error_deg: float = 5.0
    """Warn when its translation direction is further than this from the baseline (-x), degrees."""
    min_valid_fraction: float = 0.2
    """Warn when fewer than this fraction of the pixels have a valid disparity."""

    def __post_init__(self) -> None:
        if self.frames_checked < 1:
            raise ConfigError(f"stereo_check.frames_checked must be >= 1, got {self.frames_checked}")
        for name in ("max_vertical_residual_px", "max_rotation_error_deg", "max_translation_direction_error_deg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"stereo_check.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_valid_fraction <= 1:
            raise ConfigError(f"stereo_check.min_valid_fraction must be in [0, 1], got {self.min_valid_fraction}")


def _median(values: list[float]) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else None


@register_stage
class FeatureStereoCheckStage(FrameStage):
    """Calibration check of a stereo recording from dense disparity and sparse feature matches."""

    name = "stereo_check"
    impl = "features"
    version = "1"
    config_cls = StereoCheckConfig
    inputs = ("frames", "disparity", "depth")
    outputs = ("valid_fraction", "vertical_residual_px")

    def process_frames(self, ctx, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        from flowkit.calib.check import check_rectified_pair

        n = int(ctx.num_frames)
        checked = set(np.unique(np.linspace(0, n - 1, min(self.config.frames_checked, n)).round().astype(int)).tolist())
        self._pairs, self._depths_mm, self._valid = [], [], []
        for t, frame in enumerate(frames):
            valid = np.isfinite(frame["disparity.disparity_px"])
            self._valid.append(float(valid.mean()))
            z = frame["depth.depth_m"]
            zs = z[np.isfinite(z)]
            if zs.size:
                self._depths_mm.append(1000.0 * zs[:: max(1, zs.size // DEPTH_SAMPLES_PER_FRAME)])
            vres = np.nan
            if t in checked:
                pc = check_rectified_pair(frame["left"], frame["right"], ctx.rect.K_rect)
                self._pairs.append(pc)
                if pc is not None:
                    vres = pc.vertical_residual_px_median
            yield {"valid_fraction": np.float32(valid.mean()), "vertical_residual_px": np.float32(vres)}

    def finalize(self, ctx) -> tuple[Arrays, StageOutput]:
        """The episode's figures (meta) and what they say is wrong (warnings)."""
        pairs = [p for p in getattr(self, "_pairs", []) if p is not None]
        depths = np.concatenate(self._depths_mm) if getattr(self, "_depths_mm", None) else np.zeros(0)
        meta: dict = {"valid_fraction": float(np.mean(self._valid)) if getattr(self, "_valid", None) else None,
                      "frames_checked": len(getattr(self, "_pairs", [])), "frames_matched": len(pairs)}
        meta["depth_mm_p5"], meta["depth_mm_p50"], meta["depth_mm_p95"] = (
            (float(v) for v in np.percentile(depths, [5, 50, 95])) if depths.size else (None, None, None))
        from flowkit.calib.check import PairCheck

        for f in dataclasses.fields(PairCheck):  # the median over the checked frames of every figure
            meta[f.name] = _median([getattr(p, f.name) for p in pairs])
        return {}, StageOutput(meta=meta, warnings=self._warnings(meta))

    def _warnings(self, meta: dict) -> list[str]:
        cfg = self.config
        out = []
        vf = meta.get("valid_fraction")
        if vf is not None and vf < cfg.min_valid_fraction:
            out.append(f"only {100 * vf:.1f} % of the pixels have a valid disparity (limit "
                       f"{100 * cfg.min_valid_fraction:.0f} %): the disparity search range, the calibration or "
                       "swapped eyes; see the disparity stage's warnings and the figures below")
        if meta["frames_checked"] and not meta["frames_matched"]:
            out.append(f"none of the {meta['frames_checked']} checked frames had enough feature matches between "
                       "the rectified eyes to check the calibration (textureless, dark, or not the same scene?)")
        neg = meta.get("negative_disparity_fraction")
        if neg is not None and neg > 0.5:
            out.append(f"{100 * neg:.0f} % of the feature matches have negative disparity (the right eye sees points "
                       "to the right of the left eye's): the left and right eyes look swapped; swap the two "
                       "videos/topics, or the calibration's left and right cameras")
        vres = meta.get("vertical_residual_px_median")
        if vres is not None and vres > cfg.max_vertical_residual_px:
            out.append(f"matched points lie {vres:.1f} px apart vertically in the rectified pair (median; p95 "
                       f"{meta['vertical_residual_px_p95']:.1f} px, limit {cfg.max_vertical_residual_px} px): the "
                       "calibration does not rectify these images; check that it belongs to this rig and resolution "
                       "(--calibration-scale / --calibration-crop) and that the eyes are not swapped")
        rot = meta.get("rotation_error_deg")
        if rot is not None and rot > cfg.max_rotation_error_deg:
            out.append(f"the relative pose estimated from the matches rotates {rot:.2f} deg (limit "
                       f"{cfg.max_rotation_error_deg} deg) where the rectified pair should not rotate at all: the "
                       "calibration's R does not fit these images; recalibrate or check the file")
        tdir = meta.get("translation_direction_error_deg")
        if tdir is not None and tdir > cfg.max_translation_direction_error_deg and not (neg is not None and neg > 0.5):
            out.append(f"the estimated baseline direction is {tdir:.1f} deg off the rectified x axis (limit "
                       f"{cfg.max_translation_direction_error_deg} deg): the calibration's T does not fit these "
                       "images")
        return out

