"""``queries``: the initial query points Q_0 sampled on the object at frame 0 (paper Sec. III-B).

``queries: fps`` runs farthest point sampling over the frame-0 object mask, eroded by ``erode_px`` so
that queries keep off the object's silhouette (where depth mixes object and background), restricted to
pixels with valid frame-0 depth (:func:`flowkit.etl.stages.lift3d.valid_object_depth`, the same rule
the object frame's origin uses: finite, positive and within a median/MAD band of the object's depth, so a
patch of stereo outliers draws no query). Sampling runs on the back-projected 3D points by default
(``space: "3d"``) so queries spread evenly over the object's surface rather than over its image.

Outputs:

- ``queries_uv``: (K, 2) float32, pixels, left rectified image, frame 0 (pixel centres, integers).
- ``queries_rect_m``: (K, 3) float32, metres, rectified left camera frame, frame 0.

``K`` is ``num_queries`` or fewer (with a warning) when fewer valid pixels exist.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput
from flowkit.etl.stages.lift3d import (
    DEPTH_OUTLIER_MADS,
    DEPTH_OUTLIER_MIN_MM,
    check_depth_outlier_fields,
    valid_object_depth,
)
from flowkit.geometry.fps import farthest_point_sampling
from flowkit.geometry.frames import backproject

OUTLIER_WARN_FRACTION = 0.01
"""Warn when more than this share of the frame-0 object pixels are depth outliers."""


@dataclass(frozen=True, kw_only=True)
class QueriesFpsConfig(StageConfig):
    """Farthest point sampling of the initial queries."""

    num_queries: int = 64
    """K, the number of query points."""
    erode_px: int = 2
    """Erosion radius applied to the frame-0 object mask before sampling, pixels."""
    space: str = "3d"
    """Where distances are measured: ``3d`` (rectified camera frame, metres) or ``image`` (pixels)."""
    depth_outlier_mads: float = DEPTH_OUTLIER_MADS
    """Frame-0 object pixels whose depth is more than this many robust standard deviations (1.4826 MAD)
    from the object's median depth are outliers and never become queries (0: off). Keep it equal to
    ``lift3d.depth_outlier_mads``: both stages apply :func:`flowkit.etl.stages.lift3d.valid_object_depth`."""
    depth_outlier_min_mm: float = DEPTH_OUTLIER_MIN_MM
    """Smallest half-width of that band, millimetres. Keep it equal to ``lift3d.depth_outlier_min_mm``."""

    def __post_init__(self) -> None:
        check_depth_outlier_fields(self)
        if self.num_queries < 1:
            raise ConfigError(f"QueriesFpsConfig.num_queries must be >= 1, got {self.num_queries!r}")
        if self.erode_px < 0:
            raise ConfigError(f"QueriesFpsConfig.erode_px must be >= 0, got {self.erode_px!r}")
        if self.space not in ("3d", "image"):
            raise ConfigError(f"QueriesFpsConfig.space must be '3d' or 'image', got {self.space!r}")


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


class FrameZeroCore:
    """The per-frame core of a stage that reads frame 0 only (``queries``): its outputs are fixed once
    frame 0 is in, and later frames add nothing. Used by :class:`flowkit.etl.online.OnlinePerception`.

    Attributes:
        arrays: the stage's outputs (whole-episode arrays). output: its meta and warnings.
    """

    def __init__(self, arrays: Arrays, output: StageOutput):
        self.arrays = arrays
        self.output = output

    def step(self, frame: Mapping[str, np.ndarray]) -> Arrays:
        """No per-frame outputs."""
        return {}


@register_stage
class QueriesFps(EpisodeStage):
    """``queries: fps``: K farthest-point-sampled queries in the eroded frame-0 object mask."""

    name = "queries"
    impl = "fps"
    version = "2"  # 2: frame-0 depth outliers (lift3d.valid_object_depth) are never sampled
    config_cls = QueriesFpsConfig
    inputs = ("masks", "depth")
    outputs = ("queries_uv", "queries_rect_m")

    def frame_core(self, ctx: Any, inputs: Mapping[str, Arrays], frame0: Mapping[str, np.ndarray]) -> FrameZeroCore:
        """:meth:`process` on frame 0's ``masks.*`` and ``depth.depth_m`` (all it reads), for the online driver."""
        masks = {k.split(".", 1)[1]: np.asarray(v)[None] for k, v in frame0.items() if k.startswith("masks.")}
        return FrameZeroCore(*self.process(ctx, {"masks": masks, "depth": {"depth_m": np.asarray(frame0["depth.depth_m"])[None]}}))

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Sample from ``masks.object_mask[0]`` (H, W) and ``depth.depth_m[0]`` (H, W) metres."""
        cfg = self.config
        mask = np.asarray(inputs["masks"]["object_mask"][0]) > 0
        depth = np.asarray(inputs["depth"]["depth_m"][0], dtype=np.float64)
        if "tool_mask" in inputs["masks"]:
            mask &= np.asarray(inputs["masks"]["tool_mask"][0]) == 0
        if cfg.erode_px > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.erode_px + 1, 2 * cfg.erode_px + 1))
            eroded = cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        else:
            eroded = mask
        # One rule for valid depth with lift3d's origin; the band comes from the whole (uneroded) mask.
        good = valid_object_depth(depth, mask, outlier_mads=cfg.depth_outlier_mads,
                                  outlier_min_mm=cfg.depth_outlier_min_mm)
        cand = eroded & good.valid
        warnings: list[str] = []
        if good.num_outliers:
            share = good.num_outliers / max(int(mask.sum()), 1)
            if share > OUTLIER_WARN_FRACTION:
                warnings.append(
                    f"episode {ctx.episode}: {good.num_outliers} frame-0 object pixels ({100 * share:.0f} %) have "
                    f"depth more than {1e3 * good.band_m:.1f} mm from the object's median {1e3 * good.median_m:.1f} mm "
                    "and were left out of the queries (stereo outliers? check the disparity stage; "
                    "queries.depth_outlier_mads sets the band)"
                )
        if not cand.any() and mask.any():
            # A thin object vanishes under erosion; sampling the uneroded mask beats failing.
            cand = good.valid
            if cand.any():
                warnings.append(
                    f"episode {ctx.episode}: the frame-0 object mask eroded by queries.erode_px="
                    f"{cfg.erode_px} is empty; sampled the uneroded mask instead"
                )
        if not cand.any():
            raise StageError(
                f"no frame-0 object pixel with valid depth ({int(mask.sum())} object pixels, "
                f"{int((mask & np.isfinite(depth)).sum())} with depth); check the object prompt and the "
                "disparity stage (is the object inside the disparity ROI and in front of the cameras?)",
                episode=ctx.episode,
                stage=self.name,
            )
        vs, us = np.nonzero(cand)
        uv = np.stack([us, vs], axis=1).astype(np.float64)
        p_rect = backproject(uv, depth[vs, us], ctx.rect.K_rect)
        if uv.shape[0] < cfg.num_queries:
            warnings.append(
                f"episode {ctx.episode}: only {uv.shape[0]} valid object pixels at frame 0, fewer than "
                f"queries.num_queries={cfg.num_queries}; using {uv.shape[0]} queries"
            )
        idx = farthest_point_sampling(p_rect if cfg.space == "3d" else uv, cfg.num_queries)
        arrays = {
            "queries_uv": uv[idx].astype(np.float32),
            "queries_rect_m": p_rect[idx].astype(np.float32),
        }
        meta = {"num_queries": int(idx.size), "depth_outliers": good.num_outliers,
                "depth_median_m": _finite_or_none(good.median_m), "depth_band_m": _finite_or_none(good.band_m)}
        return arrays, StageOutput(meta=meta, warnings=warnings)
