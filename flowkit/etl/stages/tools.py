"""``tools``: 3D jaw keypoints, jaw closure g_t and jaw midpoint p^jaw_t per tool (paper Sec. III-B).

``tools: stereo`` lifts the tracked jaw keypoints (tip 1, tip 2, base) exactly like the object queries
(:func:`flowkit.geometry.lifting.lift_points`, object frame of ``lift3d.origin_world_m``).

- Jaw closure: ``g_t = 1`` when the 3D distance between the two tip keypoints is below
  ``d_closure_mm``. With ``hysteresis_mm > 0`` a closed jaw reopens only above
  ``d_closure_mm + hysteresis_mm``. When the distance cannot be measured (a tip lost or without valid
  depth) ``g_t`` holds its previous value; it starts open.
- Jaw midpoint: ``p^jaw_t`` is the midpoint of the two tips, the point that closes onto tissue; NaN
  unless both tips are lifted. The base keypoint is tracked and lifted (``jaw_points_obj_m[..., 2, :]``)
  but not used for the midpoint.

Outputs (n = number of tools in the prompts):

- ``jaw_points_obj_m``: (T, n, 3, 3) float32, metres, object frame, keypoints (tip 1, tip 2, base); NaN invalid.
- ``jaw_midpoint_obj_m``: (T, n, 3) float32, metres, object frame; NaN where a tip is invalid.
- ``jaw_opening_m``: (T, n) float32, metres, tip-to-tip distance; NaN where a tip is invalid.
- ``jaw_closed``: (T, n) bool, ``g_t``.
- ``tool_visible``: (T, n) bool, both tips lifted (the midpoint exists).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flowkit.errors import ConfigError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, StageConfig, StageOutput
from flowkit.geometry.lifting import LiftParams, lift_points


def jaw_closure(opening_m: np.ndarray, *, d_closure_m: float, hysteresis_m: float = 0.0) -> np.ndarray:
    """Closure ``g_t`` of one jaw from its tip-to-tip distance.

    Args:
        opening_m: (T,) distance between the two jaw-tip keypoints, metres; NaN where unmeasured.
        d_closure_m: closed when ``opening < d_closure_m``.
        hysteresis_m: once closed, open again only when ``opening > d_closure_m + hysteresis_m``.

    Returns:
        (T,) bool; an unmeasured frame holds the previous state (open before the first measurement).
    """
    d = np.asarray(opening_m, dtype=np.float64)
    g = np.zeros(d.shape[0], dtype=bool)
    state = False
    for t, x in enumerate(d):
        if np.isfinite(x):
            state = x < d_closure_m if not state else not (x > d_closure_m + hysteresis_m)
        g[t] = state
    return g


@dataclass(frozen=True, kw_only=True)
class ToolsStereoConfig(StageConfig):
    """Jaw keypoints lifted like the queries; closure from the tip distance. Lengths in millimetres."""

    d_closure_mm: float = 4.0
    """d_closure: the jaw is closed when its tips are closer than this, millimetres."""
    hysteresis_mm: float = 1.0
    """A closed jaw reopens only when its tips are farther than d_closure + this, millimetres."""
    window_radius_px: int = 2
    """Half-size r of the depth-consistency window ((2r+1)^2 pixels)."""
    depth_tol_mm: float = 5.0
    """Largest |z - median(window z)| of a lifted keypoint, millimetres."""
    min_valid_fraction: float = 0.3
    """Smallest valid fraction of the window (jaws are thin, their windows touch the background)."""

    def __post_init__(self) -> None:
        if not self.d_closure_mm > 0:
            raise ConfigError(f"ToolsStereoConfig.d_closure_mm must be > 0 (mm), got {self.d_closure_mm!r}")
        if not self.hysteresis_mm >= 0:
            raise ConfigError(f"ToolsStereoConfig.hysteresis_mm must be >= 0 (mm), got {self.hysteresis_mm!r}")
        if self.window_radius_px < 0:
            raise ConfigError(f"ToolsStereoConfig.window_radius_px must be >= 0, got {self.window_radius_px!r}")
        if not self.depth_tol_mm > 0:
            raise ConfigError(f"ToolsStereoConfig.depth_tol_mm must be > 0 (mm), got {self.depth_tol_mm!r}")
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ConfigError(
                f"ToolsStereoConfig.min_valid_fraction must be in [0, 1], got {self.min_valid_fraction!r}"
            )


@register_stage
class ToolsStereo(EpisodeStage):
    """``tools: stereo``: jaw keypoints in 3D, closure g_t and midpoint p^jaw_t per tool."""

    name = "tools"
    impl = "stereo"
    version = "1"
    config_cls = ToolsStereoConfig
    inputs = ("tracks2d", "disparity", "depth", "lift3d", "prompts")
    outputs = ("jaw_points_obj_m", "jaw_midpoint_obj_m", "jaw_opening_m", "jaw_closed", "tool_visible")

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Lift ``tracks2d.tool_kp_uv`` (T, n, 3, 2) into the object frame of ``lift3d.origin_world_m``."""
        cfg = self.config
        kp_uv = np.asarray(inputs["tracks2d"]["tool_kp_uv"], dtype=np.float64)
        kp_vis = np.asarray(inputs["tracks2d"]["tool_kp_visible"], dtype=bool)
        disp = inputs["disparity"]["disparity_px"]
        depth = inputs["depth"]["depth_m"]
        origin = np.asarray(inputs["lift3d"]["origin_world_m"], dtype=np.float64)
        T, n = kp_uv.shape[:2]
        if disp.shape[0] != T:
            raise StageError(
                f"tracks2d has {T} frames but disparity has {disp.shape[0]}; rerun the upstream stages",
                episode=ctx.episode,
                stage=self.name,
            )
        names = _tool_names(ctx, n)
        params = LiftParams(
            window_radius_px=cfg.window_radius_px,
            depth_tol_m=cfg.depth_tol_mm * 1e-3,
            min_valid_fraction=cfg.min_valid_fraction,
        )
        pts = np.full((T, n, 3, 3), np.nan)
        ok = np.zeros((T, n, 3), dtype=bool)
        for t in range(T):
            p, v = lift_points(
                kp_uv[t].reshape(-1, 2),
                kp_vis[t].reshape(-1),
                np.asarray(disp[t]),
                np.asarray(depth[t]),
                K_rect=ctx.rect.K_rect,
                baseline_m=ctx.rect.baseline_m,
                T_world_rect=ctx.rect.T_world_rect,
                origin_world_m=origin,
                params=params,
            )
            pts[t] = p.reshape(n, 3, 3)
            ok[t] = v.reshape(n, 3)
        tips_ok = ok[:, :, 0] & ok[:, :, 1]
        mid = np.where(tips_ok[..., None], 0.5 * (pts[:, :, 0] + pts[:, :, 1]), np.nan)
        opening = np.where(tips_ok, np.linalg.norm(pts[:, :, 0] - pts[:, :, 1], axis=-1), np.nan)
        closed = np.zeros((T, n), dtype=bool)
        for i in range(n):
            closed[:, i] = jaw_closure(
                opening[:, i], d_closure_m=cfg.d_closure_mm * 1e-3, hysteresis_m=cfg.hysteresis_mm * 1e-3
            )
        warnings = []
        for i in range(n):
            if not tips_ok[:, i].any():
                warnings.append(
                    f"episode {ctx.episode}: tool {names[i]!r} is never visible in 3D (both jaw tips tracked "
                    "with valid depth in no frame); it contributes no contact. Check its jaw prompts and the "
                    "tracks2d/disparity stages"
                )
        arrays = {
            "jaw_points_obj_m": pts.astype(np.float32),
            "jaw_midpoint_obj_m": mid.astype(np.float32),
            "jaw_opening_m": opening.astype(np.float32),
            "jaw_closed": closed,
            "tool_visible": tips_ok,
        }
        meta = {
            "tools": list(names),
            "visible_fraction": [float(tips_ok[:, i].mean()) for i in range(n)],
            "closed_fraction": [float(closed[:, i].mean()) for i in range(n)],
        }
        return arrays, StageOutput(meta=meta, warnings=warnings)


def _tool_names(ctx: Any, n: int) -> tuple[str, ...]:
    prompts = getattr(ctx, "prompts", None)
    names = tuple(getattr(prompts, "tool_names", ()) or ())
    return names if len(names) == n else tuple(f"tool{i}" for i in range(n))
