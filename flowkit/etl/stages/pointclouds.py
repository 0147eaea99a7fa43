"""``pointclouds``: the object point cloud P_t of every frame, the generator's observation (paper Sec. III-A).

``pointclouds: masked_depth`` per frame: the object-mask pixels not on a tool (tool mask dilated by
``tool_margin_px``, so mixed object/tool depth at the tool's silhouette is dropped) with valid depth,
back-projected with ``K_rect`` and moved into the object frame (``lift3d.origin_world_m``); then

1. statistical outlier removal (open3d ``remove_statistical_outlier(nb_neighbors, std_ratio)``),
2. voxel downsampling (``voxel_mm``; open3d ``voxel_down_sample``, voxel centroids),
3. farthest point sampling down to ``num_points`` when more remain,
4. exactly ``num_points`` rows: when fewer real points remain they are repeated cyclically
   (``points[i % count]``), and ``count`` keeps the number of real ones.

Outputs:

- ``points_obj_m``: (T, N, 3) float32, metres, object frame; rows ``count[t]:`` repeat the first
  ``count[t]`` rows; all NaN when ``count[t] == 0``.
- ``count``: (T,) int32, real points per frame (<= N).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput
from flowkit.etl.stages.masks import frame_array
from flowkit.geometry.fps import farthest_point_sampling
from flowkit.geometry.frames import backproject, transform_points, world_to_object


def resample_exact(points: np.ndarray, n: int) -> tuple[np.ndarray, int]:
    """``(n, 3)`` rows from ``points`` (M, 3): FPS when M > n, cyclic repetition when M < n; returns (rows, real count)."""
    m = points.shape[0]
    if m == 0:
        return np.full((n, 3), np.nan), 0
    if m > n:
        return points[farthest_point_sampling(points, n)], n
    return points[np.arange(n) % m], m


@dataclass(frozen=True, kw_only=True)
class PointcloudsMaskedDepthConfig(StageConfig):
    """Masked depth -> outlier removal -> voxel grid -> FPS to exactly N points."""

    num_points: int = 1024
    """N, points per frame."""
    voxel_mm: float = 1.0
    """Voxel edge of the downsampling grid, millimetres (0 disables it)."""
    outlier_neighbors: int = 20
    """Neighbours of the statistical outlier removal (0 disables it)."""
    outlier_std_ratio: float = 2.0
    """A point is an outlier when its mean neighbour distance exceeds mean + std_ratio * std."""
    tool_margin_px: int = 2
    """Dilation of the tool mask before it is removed from the object mask, pixels."""

    def __post_init__(self) -> None:
        if self.num_points < 1:
            raise ConfigError(f"PointcloudsMaskedDepthConfig.num_points must be >= 1, got {self.num_points!r}")
        if not self.voxel_mm >= 0:
            raise ConfigError(f"PointcloudsMaskedDepthConfig.voxel_mm must be >= 0 (mm), got {self.voxel_mm!r}")
        if self.outlier_neighbors < 0:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.outlier_neighbors must be >= 0, got {self.outlier_neighbors!r}"
            )
        if not self.outlier_std_ratio > 0:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.outlier_std_ratio must be > 0, got {self.outlier_std_ratio!r}"
            )
        if self.tool_margin_px < 0:
            raise ConfigError(f"PointcloudsMaskedDepthConfig.tool_margin_px must be >= 0, got {self.tool_margin_px!r}")


@register_stage
class PointcloudsMaskedDepth(FrameStage):
    """``pointclouds: masked_depth``: P_t from the masked depth map, N points in the object frame."""

    name = "pointclouds"
    impl = "masked_depth"
    version = "1"
    config_cls = PointcloudsMaskedDepthConfig
    inputs = ("masks", "depth", "lift3d")
    outputs = ("points_obj_m", "count")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Yield ``points_obj_m`` (N, 3) float32 and ``count`` () int32 per frame."""
        self._empty: list[int] = []
        origin = np.asarray(inputs["lift3d"]["origin_world_m"], dtype=np.float64)
        return self._run(ctx, inputs, frames, origin)

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """A warning naming the episode and the frames without any object point."""
        warnings = []
        if self._empty:
            shown = ", ".join(map(str, self._empty[:10])) + (" ..." if len(self._empty) > 10 else "")
            warnings.append(
                f"episode {ctx.episode}: {len(self._empty)} frame(s) have no object point with valid depth "
                f"(frames {shown}); their point clouds are NaN with count 0"
            )
        return {}, StageOutput(warnings=warnings)

    def _run(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays], origin: np.ndarray) -> Iterator[Arrays]:
        cfg = self.config
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.tool_margin_px + 1,) * 2)
        for t, item in enumerate(frames):
            mask = frame_array(item, inputs, "masks", "object_mask", t) > 0
            tools = frame_array(item, inputs, "masks", "tool_mask", t) > 0
            depth = frame_array(item, inputs, "depth", "depth_m", t).astype(np.float64)
            if cfg.tool_margin_px:
                tools = cv2.dilate(tools.astype(np.uint8), kernel) > 0
            keep = mask & ~tools & np.isfinite(depth) & (depth > 0)
            vs, us = np.nonzero(keep)
            p_rect = backproject(np.stack([us, vs], axis=1).astype(np.float64), depth[vs, us], ctx.rect.K_rect)
            pts = world_to_object(transform_points(ctx.rect.T_world_rect, p_rect), origin)
            pts = self._clean(pts)
            rows, count = resample_exact(pts, cfg.num_points)
            if count == 0:
                self._empty.append(t)
            yield {"points_obj_m": rows.astype(np.float32), "count": np.asarray(count, dtype=np.int32)}

    def _clean(self, pts: np.ndarray) -> np.ndarray:
        """Statistical outlier removal then voxel downsampling (open3d), (M, 3) metres -> (M', 3)."""
        cfg = self.config
        if pts.shape[0] == 0:
            return pts
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        if cfg.outlier_neighbors > 0 and pts.shape[0] > cfg.outlier_neighbors:
            pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std_ratio)
        if cfg.voxel_mm > 0:
            pcd = pcd.voxel_down_sample(cfg.voxel_mm * 1e-3)
        return np.asarray(pcd.points, dtype=np.float64)
