"""``lift3d``: the 2D query tracks lifted to 3D in the canonical object frame (paper Sec. III-A/B).

``lift3d: stereo``: each tracked pixel ``(u, v)`` takes the disparity ``d`` bilinearly sampled at it
(invalid neighbours ignored), ``z = fx B / d``, ``x_rect = z K_rect^-1 (u, v, 1)``, then
``x_world = T_world_rect x_rect`` and ``x_obj = x_world - origin_world_m``. With an ``egomotion`` stage in
the pipeline, frame ``t`` uses ``T_world_rect @ egomotion.T_cam0_camt_m[t]`` (a moving endoscope). The object frame
``T_world_obj = (I, center(^wP_0))`` has the world's orientation and its origin at the centroid of the
initial object point cloud ``^wP_0``: all frame-0 object-mask pixels (minus tools) with valid depth,
back-projected into the world. Valid frame-0 depth is :func:`valid_object_depth`, the one rule the
``queries`` stage samples from too: finite, positive and inside a median/MAD band of the object's depth
(``depth_outlier_mads``, ``depth_outlier_min_mm``), so a patch of stereo outliers neither draws queries
nor drags the origin.

The per-query visibility ``v_t^i`` of Eq. (4) is 1 only when the query is tracked at ``t``, its disparity
is valid, and its depth agrees with the median depth of the ``(2r+1)^2`` window around it within
``depth_tol_mm`` (with at least ``min_valid_fraction`` of the window valid).

Outputs:

- ``queries_obj_m``: (T, K, 3) float32, metres, object frame; NaN where ``visibility`` is False.
- ``visibility``: (T, K) bool, ``v_t^i``.
- ``origin_world_m``: (3,) float64, metres, world frame: the object frame's origin.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flowkit.errors import ConfigError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput
from flowkit.geometry.frames import backproject, object_origin_world, transform_points
from flowkit.geometry.lifting import LiftParams, lift_points

DEPTH_OUTLIER_MADS = 4.0
"""Default half-width of the accepted object depth band, in robust standard deviations (1.4826 MAD)."""
DEPTH_OUTLIER_MIN_MM = 10.0
"""Default smallest half-width of that band, millimetres (a flat, fronto-parallel object has MAD ~ 0)."""


@dataclass(frozen=True)
class ObjectDepth:
    """Which frame-0 object pixels have valid depth (:func:`valid_object_depth`).

    ``valid``: (H, W) bool. ``median_m``: median depth of the finite, positive object pixels, metres
    (NaN when there are none). ``band_m``: half-width of the accepted band around it, metres (inf when
    outlier rejection is off). ``num_outliers``: finite, positive object pixels outside the band.
    """

    valid: np.ndarray
    median_m: float
    band_m: float
    num_outliers: int


def valid_object_depth(
    depth_m: np.ndarray, mask: np.ndarray, *, outlier_mads: float = DEPTH_OUTLIER_MADS,
    outlier_min_mm: float = DEPTH_OUTLIER_MIN_MM,
) -> ObjectDepth:
    """THE definition of valid frame-0 object depth, shared by ``queries`` (FPS candidates) and ``lift3d``
    (the object frame's origin, the centroid of ^wP_0).

    A pixel of ``mask`` (H, W) bool is valid when its ``depth_m`` (H, W, metres) is finite, positive and
    within ``max(outlier_mads * 1.4826 * MAD, outlier_min_mm)`` of the median depth of all such object
    pixels (MAD: median absolute deviation from that median). A median/MAD band survives up to half the
    object being outliers; it removes patches of stereo mismatches (e.g. 286-394 mm on a 109 mm surface)
    that a local window test keeps, because such a patch is consistent with itself. ``outlier_mads`` 0
    turns the band off (finite, positive depth only).
    """
    mask = np.asarray(mask, dtype=bool)
    depth = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = mask & np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return ObjectDepth(valid=valid, median_m=float("nan"), band_m=float("inf"), num_outliers=0)
    z = depth[valid]
    med = float(np.median(z))
    if outlier_mads <= 0:
        return ObjectDepth(valid=valid, median_m=med, band_m=float("inf"), num_outliers=0)
    mad = float(np.median(np.abs(z - med)))
    band = max(outlier_mads * 1.4826 * mad, outlier_min_mm * 1e-3)
    inside = np.abs(depth - med) <= band
    out = valid & ~inside
    return ObjectDepth(valid=valid & inside, median_m=med, band_m=band, num_outliers=int(out.sum()))


def check_depth_outlier_fields(cfg: Any) -> None:
    """Validate ``depth_outlier_mads`` and ``depth_outlier_min_mm`` of a stage config (queries, lift3d)."""
    name = type(cfg).__name__
    if not cfg.depth_outlier_mads >= 0:
        raise ConfigError(f"{name}.depth_outlier_mads must be >= 0 (0 turns the band off), got {cfg.depth_outlier_mads!r}")
    if not cfg.depth_outlier_min_mm > 0:
        raise ConfigError(f"{name}.depth_outlier_min_mm must be > 0 (mm), got {cfg.depth_outlier_min_mm!r}")


@dataclass(frozen=True, kw_only=True)
class Lift3dStereoConfig(StageConfig):
    """Inverse projection with the rectified intrinsics and the stereo disparity."""

    window_radius_px: int = 2
    """Half-size r of the depth-consistency window ((2r+1)^2 pixels)."""
    depth_tol_mm: float = 5.0
    """Largest |z - median(window z)| of a visible query, millimetres."""
    min_valid_fraction: float = 0.5
    """Smallest fraction of the window with valid depth for a visible query."""
    depth_outlier_mads: float = DEPTH_OUTLIER_MADS
    """Frame-0 object pixels whose depth is more than this many robust standard deviations (1.4826 MAD)
    from the object's median depth are outliers and stay out of the object frame's origin (0: off).
    Keep it equal to ``queries.depth_outlier_mads``: both stages apply :func:`valid_object_depth`."""
    depth_outlier_min_mm: float = DEPTH_OUTLIER_MIN_MM
    """Smallest half-width of that band, millimetres. Keep it equal to ``queries.depth_outlier_min_mm``."""

    def __post_init__(self) -> None:
        check_depth_outlier_fields(self)
        if self.window_radius_px < 0:
            raise ConfigError(f"Lift3dStereoConfig.window_radius_px must be >= 0, got {self.window_radius_px!r}")
        if not self.depth_tol_mm > 0:
            raise ConfigError(f"Lift3dStereoConfig.depth_tol_mm must be > 0 (mm), got {self.depth_tol_mm!r}")
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ConfigError(
                f"Lift3dStereoConfig.min_valid_fraction must be in [0, 1], got {self.min_valid_fraction!r}"
            )

    def lift_params(self) -> LiftParams:
        """The same rule in metres, for :func:`flowkit.geometry.lifting.lift_points`."""
        return LiftParams(
            window_radius_px=self.window_radius_px,
            depth_tol_m=self.depth_tol_mm * 1e-3,
            min_valid_fraction=self.min_valid_fraction,
        )


def initial_object_origin(
    ctx: Any, object_mask0: np.ndarray, tool_mask0: np.ndarray | None, depth0_m: np.ndarray, *,
    outlier_mads: float = DEPTH_OUTLIER_MADS, outlier_min_mm: float = DEPTH_OUTLIER_MIN_MM,
) -> np.ndarray:
    """``center(^wP_0)``: centroid in the world of the frame-0 object pixels with valid depth, (3,) metres.

    ``object_mask0``/``tool_mask0``: (H, W) frame-0 masks; ``depth0_m``: (H, W) frame-0 depth, metres.
    Valid depth is :func:`valid_object_depth` (the same rule as the ``queries`` stage's candidates).
    Raises :class:`StageError` naming the episode when no object pixel has valid depth.
    """
    mask = np.asarray(object_mask0) > 0
    if tool_mask0 is not None:
        mask &= np.asarray(tool_mask0) == 0
    depth = np.asarray(depth0_m, dtype=np.float64)
    mask = valid_object_depth(depth, mask, outlier_mads=outlier_mads, outlier_min_mm=outlier_min_mm).valid
    if not mask.any():
        raise StageError(
            "the frame-0 object mask has no pixel with valid depth, so the object frame (centroid of the "
            "initial point cloud) is undefined; check the masks and disparity stages",
            episode=ctx.episode,
            stage="lift3d",
        )
    vs, us = np.nonzero(mask)
    p_rect = backproject(np.stack([us, vs], axis=1).astype(np.float64), depth[vs, us], ctx.rect.K_rect)
    return object_origin_world(transform_points(ctx.rect.T_world_rect, p_rect))


def camera_pose_world(rect: Any, frame: Mapping[str, np.ndarray]) -> np.ndarray:
    """(4, 4) pose of frame ``t``'s rectified left camera in the world: ``rect.T_world_rect`` (frame 0's), times
    ``frame["egomotion.T_cam0_camt_m"]`` when the pipeline has an ``egomotion`` stage (lift3d, tools, pointclouds)."""
    T = np.asarray(rect.T_world_rect, dtype=np.float64)
    if "egomotion.T_cam0_camt_m" in frame:
        T = T @ np.asarray(frame["egomotion.T_cam0_camt_m"], dtype=np.float64)
    return T


def egomotion_frame(inputs: Mapping[str, Arrays], t: int) -> dict[str, np.ndarray]:
    """``{"egomotion.T_cam0_camt_m": (4, 4)}`` of frame ``t`` when ``inputs`` hold an ``egomotion`` stage, else ``{}``."""
    if "egomotion" not in inputs:
        return {}
    return {"egomotion.T_cam0_camt_m": np.asarray(inputs["egomotion"]["T_cam0_camt_m"][t])}


class Lift3dCore:
    """The per-frame core of ``lift3d: stereo``, shared by :meth:`Lift3dStereo.process` (the offline
    episode runner) and :class:`flowkit.etl.online.OnlinePerception` (frame by frame).

    Built from frame 0 (the object frame's origin ``center(^wP_0)`` is fixed there); :meth:`step` then
    lifts one frame at a time and keeps no state, so frame ``t``'s output needs only frame ``t``'s inputs.

    Attributes:
        arrays: the stage's whole-episode outputs known after frame 0: ``origin_world_m`` (3,) float64,
            metres, world frame.
    """

    def __init__(self, ctx: Any, config: Lift3dStereoConfig, frame0: Mapping[str, np.ndarray]):
        tools0 = frame0.get("masks.tool_mask")
        self.ctx = ctx
        self.params = config.lift_params()
        self.origin_world_m = initial_object_origin(
            ctx, frame0["masks.object_mask"], tools0, frame0["depth.depth_m"],
            outlier_mads=config.depth_outlier_mads, outlier_min_mm=config.depth_outlier_min_mm)
        self.arrays: Arrays = {"origin_world_m": self.origin_world_m}

    def step(self, frame: Mapping[str, np.ndarray]) -> Arrays:
        """One frame: ``tracks2d.tracks_uv`` (K, 2) pixels, ``tracks2d.visible`` (K,), ``disparity.disparity_px``
        and ``depth.depth_m`` (H, W) -> ``queries_obj_m`` (K, 3) float32 metres, object frame (NaN where not
        visible) and ``visibility`` (K,) bool, ``v_t^i``."""
        rect = self.ctx.rect
        p, v = lift_points(
            np.asarray(frame["tracks2d.tracks_uv"], dtype=np.float64),
            np.asarray(frame["tracks2d.visible"], dtype=bool),
            np.asarray(frame["disparity.disparity_px"]),
            np.asarray(frame["depth.depth_m"]),
            K_rect=rect.K_rect,
            baseline_m=rect.baseline_m,
            T_world_rect=camera_pose_world(rect, frame),
            origin_world_m=self.origin_world_m,
            params=self.params,
        )
        return {"queries_obj_m": p.astype(np.float32), "visibility": v}


@register_stage
class Lift3dStereo(EpisodeStage):
    """``lift3d: stereo``: tracks2d + disparity -> object-frame 3D query trajectories and v_t^i."""

    name = "lift3d"
    impl = "stereo"
    version = "2"  # 2: frame-0 depth outliers (valid_object_depth) stay out of the origin
    config_cls = Lift3dStereoConfig
    inputs = ("tracks2d", "disparity", "depth", "masks")
    optional_inputs = ("egomotion",)  # a moving endoscope: frame t in the frame-0 camera
    outputs = ("queries_obj_m", "visibility", "origin_world_m")

    def frame_core(self, ctx: Any, inputs: Mapping[str, Arrays], frame0: Mapping[str, np.ndarray]) -> Lift3dCore:
        """The causal per-frame core (:class:`Lift3dCore`), from frame 0's ``masks.*`` and ``depth.depth_m``."""
        return Lift3dCore(ctx, self.config, frame0)

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Lift ``tracks2d.tracks_uv`` (T, K, 2) with ``disparity.disparity_px`` and ``depth.depth_m`` (T, H, W)."""
        tracks = inputs["tracks2d"]["tracks_uv"]
        tracked = inputs["tracks2d"]["visible"]
        disp = inputs["disparity"]["disparity_px"]
        depth = inputs["depth"]["depth_m"]
        masks = inputs["masks"]
        T, K = tracks.shape[:2]
        if disp.shape[0] != T or depth.shape[0] != T:
            raise StageError(
                f"tracks2d has {T} frames but disparity has {disp.shape[0]} and depth {depth.shape[0]}; rerun "
                "the upstream stages on the same episode",
                episode=ctx.episode,
                stage=self.name,
            )
        frame0 = {"masks.object_mask": masks["object_mask"][0], "depth.depth_m": depth[0]}
        if "tool_mask" in masks:
            frame0["masks.tool_mask"] = masks["tool_mask"][0]
        core = self.frame_core(ctx, inputs, frame0)
        origin = core.origin_world_m
        out = np.full((T, K, 3), np.nan, dtype=np.float32)
        vis = np.zeros((T, K), dtype=bool)
        for t in range(T):  # one frame of the (possibly memory-mapped) maps at a time
            step = core.step({"tracks2d.tracks_uv": tracks[t], "tracks2d.visible": tracked[t],
                              "disparity.disparity_px": disp[t], "depth.depth_m": depth[t],
                              **egomotion_frame(inputs, t)})
            out[t] = step["queries_obj_m"]
            vis[t] = step["visibility"]
        if not vis.any():
            raise StageError(
                "no query has a valid, consistent depth in any frame (every query lost); check the disparity "
                "stage on the object and the tracks2d stage, or raise lift3d.depth_tol_mm",
                episode=ctx.episode,
                stage=self.name,
            )
        warnings = []
        never = np.flatnonzero(~vis.any(axis=0))
        if never.size:
            warnings.append(
                f"episode {ctx.episode}: {never.size} of {K} queries never have valid depth (queries {never.tolist()[:10]}"
                f"{'...' if never.size > 10 else ''})"
            )
        lost_from = all_lost_from(vis)
        if lost_from is not None:
            warnings.append(
                f"episode {ctx.episode}: every query is lost from frame {lost_from} to the end ({T - lost_from} of {T} "
                "frames): the object's tracks end there, so its flow after that frame is unsupervised and its contact "
                "is computed on positions held from before. A lifted thin needle is the known case (docs/extraction.md, "
                "\"Known limitations\"); check the tracks2d and masks stages on this episode in rerun")
        meta = {"visible_fraction": float(vis.mean()), "origin_world_m": origin.tolist(), "all_lost_from": lost_from}
        return {"queries_obj_m": out, "visibility": vis, "origin_world_m": origin}, StageOutput(meta=meta, warnings=warnings)


#: :func:`all_lost_from` reports a tail of lost frames only from this many frames and this share of the episode.
ALL_LOST_MIN_FRAMES = 5
ALL_LOST_MIN_SHARE = 0.1


def all_lost_from(visibility: np.ndarray) -> int | None:
    """The first frame of the tail in which no query is visible, or None when there is none worth a warning.

    ``visibility``: (T, K) bool. A tail counts when it is at least ``ALL_LOST_MIN_FRAMES`` frames and
    ``ALL_LOST_MIN_SHARE`` of the episode long (a last frame or two without tracks is an ordinary occlusion).
    """
    any_vis = np.asarray(visibility, dtype=bool).any(axis=1)
    T = len(any_vis)
    if T == 0 or not any_vis.any():
        return None
    start = int(np.flatnonzero(any_vis)[-1]) + 1
    n = T - start
    return start if n >= ALL_LOST_MIN_FRAMES and n >= ALL_LOST_MIN_SHARE * T else None
