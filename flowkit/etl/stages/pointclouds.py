"""``pointclouds``: the object point cloud P_t of every frame, the generator's observation (paper Sec. III-A).

``pointclouds: masked_depth`` per frame: the object-mask pixels not on a tool (tool mask dilated by
``tool_margin_px``, so mixed object/tool depth at the tool's silhouette is dropped) with valid depth,
back-projected with ``K_rect`` and moved into the object frame (``lift3d.origin_world_m``; frame ``t``
through ``egomotion.T_cam0_camt_m[t]`` when the pipeline has it); then

1. voxel downsampling (``voxel_mm``; open3d ``voxel_down_sample``, voxel centroids), first, so that
   the cost of what follows depends on the object's extent in millimetres, not on its area in pixels
   (a 640x480 soft-tissue mask holds ~10^5 points, its 1 mm voxel grid a few thousand); when more than
   ``max_voxels`` voxels remain, their centroids are voxelised again with a coarser edge (scaled by
   ``sqrt(count / max_voxels)``, since the points lie on a surface) until at most ``max_voxels`` do,
2. statistical outlier removal (open3d ``remove_statistical_outlier(nb_neighbors, std_ratio)``) on the
   voxel centroids: a flying pixel at a depth edge makes a voxel of its own, far from its neighbours;
   then cluster-level removal: open3d's DBSCAN (``cluster_dbscan``, radius ``cluster_eps_mm`` or 3x the
   point spacing, the larger of the voxel edge and the pixel pitch ``z / fx``, ``cluster_min_points``) keeps the largest cluster and every cluster or point
   within ``cluster_keep_gap_mm`` of it, so a detached clump of stereo outliers (dense enough to pass
   the statistical test, e.g. 28 of 1024 points 30 mm behind the surface) is removed,
3. farthest point sampling down to ``num_points`` when more remain
   (:func:`flowkit.geometry.fps.farthest_point_rows`, started at the point nearest the centroid, rows kept
   in input order; open3d's C++ loop when installed, which picks the same rows),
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
from flowkit.geometry.fps import farthest_point_rows
from flowkit.geometry.frames import world_to_object


def resample_exact(points: np.ndarray, n: int, *, fast: bool = True) -> tuple[np.ndarray, int]:
    """``(n, 3)`` rows from ``points`` (M, 3): FPS when M > n, cyclic repetition when M < n; returns (rows, real count).

    FPS is :func:`flowkit.geometry.fps.farthest_point_rows`: the rows of
    :func:`flowkit.geometry.fps.farthest_point_sampling` (started at the point nearest the centroid), in
    input order. ``fast`` lets it run in open3d's C++ loop, which picks the same rows; ``fast=False`` forces
    the numpy loop (same output, O(M n)).
    """
    m = points.shape[0]
    if m == 0:
        return np.full((n, 3), np.nan), 0
    if m > n:
        return farthest_point_rows(points, n, use_open3d=fast), n
    return points[np.arange(n) % m], m


def _pixels_to_object(us: np.ndarray, vs: np.ndarray, z: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """:func:`flowkit.geometry.frames.backproject` of pixels ``(us, vs)`` at depths ``z`` with ``K``, then
    ``T`` (4, 4) applied column by column: the same float64 arithmetic, without building the (M, 2) pixel
    and (M, 3) camera-frame arrays in between (a (M, 3) x (3, 3) BLAS call would cost more than the
    arithmetic for M ~ 10^5). (M, 3) float64."""
    K = np.asarray(K, dtype=np.float64)
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    y = (vs.astype(np.float64) - cy) / fy
    x = (us.astype(np.float64) - cx - s * y) / fx
    x *= z
    y *= z
    out = np.empty((z.shape[0], 3), dtype=np.float64)
    for i in range(3):
        out[:, i] = x * T[i, 0] + y * T[i, 1] + z * T[i, 2] + T[i, 3]
    return out


@dataclass(frozen=True, kw_only=True)
class PointcloudsMaskedDepthConfig(StageConfig):
    """Masked depth -> voxel grid -> outlier removal -> FPS to exactly N points."""

    num_points: int = 1024
    """N, points per frame."""
    voxel_mm: float = 1.0
    """Voxel edge of the downsampling grid, millimetres (0 disables it)."""
    max_voxels: int = 4096
    """At most this many voxel centroids go on to outlier removal and FPS (coarser voxels beyond it);
    bounds the per-frame cost on large objects. 0 disables the bound."""
    outlier_neighbors: int = 20
    """Neighbours of the statistical outlier removal (0 disables it)."""
    outlier_std_ratio: float = 2.0
    """A point is an outlier when its mean neighbour distance exceeds mean + std_ratio * std."""
    tool_margin_px: int = 2
    """Dilation of the tool mask before it is removed from the object mask, pixels."""
    cluster_eps_mm: float = 3.0
    """DBSCAN neighbourhood radius of the cluster-level outlier removal, millimetres (0 disables it);
    raised to 3x the cloud's point spacing (the larger of the voxel edge and the pixel pitch z / fx) when
    the cloud is sparser than that."""
    cluster_min_points: int = 4
    """DBSCAN's core-point count: a point with fewer neighbours within the radius joins no cluster alone."""
    cluster_keep_gap_mm: float = 15.0
    """Besides the largest cluster, keep every cluster (and unclustered point) within this distance of it,
    millimetres: an object cut in two by a tool stays whole, a detached patch of stereo outliers farther
    off goes."""

    def __post_init__(self) -> None:
        if not self.cluster_eps_mm >= 0:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.cluster_eps_mm must be >= 0 (mm; 0 disables), got {self.cluster_eps_mm!r}"
            )
        if self.cluster_min_points < 1:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.cluster_min_points must be >= 1, got {self.cluster_min_points!r}"
            )
        if not self.cluster_keep_gap_mm >= 0:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.cluster_keep_gap_mm must be >= 0 (mm), got {self.cluster_keep_gap_mm!r}"
            )
        if self.num_points < 1:
            raise ConfigError(f"PointcloudsMaskedDepthConfig.num_points must be >= 1, got {self.num_points!r}")
        if not self.voxel_mm >= 0:
            raise ConfigError(f"PointcloudsMaskedDepthConfig.voxel_mm must be >= 0 (mm), got {self.voxel_mm!r}")
        if self.max_voxels and self.max_voxels < self.num_points:
            raise ConfigError(
                f"PointcloudsMaskedDepthConfig.max_voxels must be 0 or >= num_points ({self.num_points}), "
                f"got {self.max_voxels!r}"
            )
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
    version = "3"  # 3: cluster-level outlier removal (DBSCAN)
    config_cls = PointcloudsMaskedDepthConfig
    inputs = ("masks", "depth", "lift3d")
    optional_inputs = ("egomotion",)  # a moving endoscope: frame t through T_cam0_camt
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
        # rectified camera -> world -> object frame (a translation of the world, lift3d's origin)
        T_obj_rect = np.asarray(ctx.rect.T_world_rect, dtype=np.float64).copy()
        T_obj_rect[:3, 3] = world_to_object(T_obj_rect[:3, 3], origin)
        for t, item in enumerate(frames):
            mask = frame_array(item, inputs, "masks", "object_mask", t) > 0
            tools = frame_array(item, inputs, "masks", "tool_mask", t)
            depth = frame_array(item, inputs, "depth", "depth_m", t)
            # Work on the object's box grown by the tool margin: a tool pixel farther out cannot reach
            # an object pixel through the dilation.
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            m = cfg.tool_margin_px
            v0, u0 = (max(int(rows[0]) - m, 0), max(int(cols[0]) - m, 0)) if rows.size else (0, 0)
            v1, u1 = (int(rows[-1]) + 1 + m, int(cols[-1]) + 1 + m) if rows.size else (0, 0)
            tools = tools[v0:v1, u0:u1] > 0
            if m and tools.size:
                tools = cv2.dilate(tools.astype(np.uint8), kernel) > 0
            vs, us = np.nonzero(mask[v0:v1, u0:u1] & ~tools)
            vs, us = vs + v0, us + u0
            z = depth[vs, us].astype(np.float64)
            ok = np.isfinite(z) & (z > 0)
            vs, us, z = vs[ok], us[ok], z[ok]
            T_obj_camt = T_obj_rect  # frame t's camera -> object frame (frame 0's without egomotion)
            if "egomotion" in inputs:
                T_obj_camt = T_obj_rect @ frame_array(item, inputs, "egomotion", "T_cam0_camt_m", t).astype(np.float64)
            pts = _pixels_to_object(us, vs, z, ctx.rect.K_rect, T_obj_camt)
            # the cloud's point spacing before voxels: the pixel pitch on the surface, z / fx
            pitch_m = float(np.median(z)) / float(ctx.rect.K_rect[0, 0]) if z.size else 0.0
            pts = self._clean(pts, pixel_pitch_m=pitch_m)
            rows, count = resample_exact(pts, cfg.num_points, fast=True)
            if count == 0:
                self._empty.append(t)
            yield {"points_obj_m": rows.astype(np.float32), "count": np.asarray(count, dtype=np.int32)}

    def _clean(self, pts: np.ndarray, *, pixel_pitch_m: float | None = None) -> np.ndarray:
        """Voxel downsampling, statistical outlier removal, then cluster-level removal (open3d), (M, 3)
        metres -> (M', 3). ``pixel_pitch_m``: the back-projected pixels' spacing (``z / fx``); with the
        voxel edge it gives the cloud's spacing for DBSCAN's radius. None: measured (nearest neighbours)."""
        cfg = self.config
        if pts.shape[0] == 0:
            return pts
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        edge = 0.0
        if cfg.voxel_mm > 0:
            edge = cfg.voxel_mm * 1e-3
            pcd = pcd.voxel_down_sample(edge)
            for _ in range(4):  # each pass shrinks the count ~by the asked factor; 4 is plenty
                n = len(pcd.points)
                if not cfg.max_voxels or n <= cfg.max_voxels:
                    break
                edge *= 1.05 * np.sqrt(n / cfg.max_voxels)
                pcd = pcd.voxel_down_sample(edge)
        if cfg.outlier_neighbors > 0 and len(pcd.points) > cfg.outlier_neighbors:
            pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std_ratio)
        if cfg.cluster_eps_mm > 0 and len(pcd.points) > cfg.cluster_min_points:
            spacing = None if pixel_pitch_m is None else max(edge, pixel_pitch_m)
            pcd = pcd.select_by_index(self._main_cluster(pcd, spacing).tolist())
        return np.asarray(pcd.points, dtype=np.float64)

    def _main_cluster(self, pcd: Any, spacing_m: float | None) -> np.ndarray:
        """Indices of the points kept by the cluster-level removal: open3d's DBSCAN (``cluster_dbscan``),
        then the largest cluster and whatever lies within ``cluster_keep_gap_mm`` of it.

        A clump of stereo outliers is dense enough to pass the statistical removal (its points are each
        other's neighbours) but is detached from the surface; DBSCAN separates it.
        """
        from scipy.spatial import cKDTree

        cfg = self.config
        if spacing_m is None:
            spacing_m = float(np.median(np.asarray(pcd.compute_nearest_neighbor_distance())))
        eps = max(cfg.cluster_eps_mm * 1e-3, 3.0 * spacing_m)
        labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=cfg.cluster_min_points))
        if labels.size == 0 or labels.max() < 0:
            return np.arange(labels.size)  # no cluster at all: nothing to compare against, keep the cloud
        sizes = np.bincount(labels[labels >= 0])
        main = labels == int(np.argmax(sizes))
        if main.all():
            return np.arange(labels.size)
        pts = np.asarray(pcd.points)
        gap, _ = cKDTree(pts[main]).query(pts[~main], distance_upper_bound=cfg.cluster_keep_gap_mm * 1e-3 + 1e-12)
        keep = main.copy()
        near = np.isfinite(gap)
        # a cluster stays whole or goes whole: kept when any of its points is near the main one
        others = labels[~main]
        near_labels = np.unique(others[near & (others >= 0)])
        keep[~main] = near | np.isin(others, near_labels)
        return np.flatnonzero(keep)
