"""``tools``: 3D jaw keypoints, jaw closure g_t and jaw midpoint p^jaw_t per tool (paper Sec. III-B).

``tools: stereo`` lifts the jaw keypoints of ``tracks2d`` (tip 1, tip 2, base) into the object frame of
``lift3d.origin_world_m`` (frame ``t`` through ``egomotion.T_cam0_camt_m[t]`` when the pipeline has it).

- Depth (``depth_source: tool_mask``, default): jaws are thin, so the disparity at a tip pixel is often
  invalid or belongs to the tissue behind it. Each keypoint takes the median valid depth of the pixels of
  its own tool mask (``masks.tool_mask`` bit) within ``mask_radius_px`` of it (twice that radius when
  fewer than ``min_mask_pixels`` are valid); the base's depth is pushed back by ``base_depth_offset_mm``
  (the pivot is on the instrument's axis, the visible clevis surface in front of it). A tip without
  any depth takes its base's depth, and the base the depth of the tips. The two tips share their mean depth, so that the opening is measured mostly in
  the image plane, where it is precise (depth is the weak axis of a 5 mm baseline).
  Rigid-bar constraint (``jaw_length_mm > 0``, default 10): the mask depth at a tip pixel is the weakest
  of all (a thin jaw over the tissue; it read 1.5-10 mm too near on the simulator), whereas the base is
  on the large clevis and a jaw branch is a rigid bar of known length. The tips' midpoint is therefore
  placed on its pixel's ray at ``jaw_length_mm`` from the lifted base
  (:func:`flowkit.geometry.jaws.point_on_ray_at_distance`; of the two solutions, in front of and behind
  the base, ``jaw_direction: away`` (default) takes the one behind it: the instrument enters from the
  camera side, so its jaws point away from the camera (on the simulator the true tips are 8-9 mm behind
  the pivot in every frame, whereas the tips' mask depth picked the front solution in 5-40 % of the
  frames); ``mask_depth`` takes the one nearer the tips' mask depth), or, when that ray passes beyond reach, at that distance
  towards the ray's closest point; the two tips keep their image-plane offsets around it. The tip pixel
  is the silhouette's far end, ``tip_extent_mm`` beyond the branch's tip point: the bar is solved for
  ``jaw_length_mm + tip_extent_mm`` and the tips are moved back along the base-tip line to ``jaw_length_mm``.
  ``depth_source: point`` lifts each keypoint at its own pixel, exactly like the queries
  (:func:`flowkit.geometry.lifting.lift_points`).
- Jaw closure: ``g_t = 1`` when the 3D distance between the two tip keypoints is below
  ``d_closure_mm``. With ``hysteresis_mm > 0`` a closed jaw reopens only above
  ``d_closure_mm + hysteresis_mm``. When the distance cannot be measured (a tip lost or without valid
  depth) ``g_t`` holds its previous value; it starts open.
- Jaw midpoint ``p^jaw_t`` (``midpoint: grasp_center``, default): the centre of the grasping region,
  halfway between the base (pivot) and the midpoint of the two tips: what closes onto the object is the
  whole jaw, not only its tips (the simulator's ground-truth contact uses the same point).
  ``midpoint: tips``: the midpoint of the two tips. NaN unless the keypoints it needs are lifted.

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
from flowkit.etl.stages.lift3d import camera_pose_world, egomotion_frame
from flowkit.geometry.frames import backproject, transform_points, world_to_object
from flowkit.geometry.jaws import point_on_ray_at_distance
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
        state = closure_step(state, float(x), d_closure_m=d_closure_m, hysteresis_m=hysteresis_m)
        g[t] = state
    return g


def closure_step(closed: bool, opening_m: float, *, d_closure_m: float, hysteresis_m: float = 0.0) -> bool:
    """One frame of :func:`jaw_closure`: ``g_t`` from ``g_{t-1}`` (``closed``) and this frame's opening (metres,
    NaN when unmeasured: the state holds)."""
    if np.isfinite(opening_m):
        return bool(opening_m < d_closure_m) if not closed else not (opening_m > d_closure_m + hysteresis_m)
    return closed


@dataclass(frozen=True, kw_only=True)
class ToolsStereoConfig(StageConfig):
    """Jaw keypoints lifted like the queries; closure from the tip distance. Lengths in millimetres."""

    pixel_fields = ("mask_radius_px", "window_radius_px")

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
    depth_source: str = "tool_mask"
    """``tool_mask``: median depth of the tool's mask pixels around each keypoint; ``point``: like the queries."""
    mask_radius_px: int = 6
    """Half-size of the square around a keypoint whose tool-mask depths are pooled, pixels."""
    min_mask_pixels: int = 3
    """Fewest valid tool-mask depths for a keypoint (else the radius doubles, then the fallbacks apply)."""
    base_depth_offset_mm: float = 3.0
    """Added to the base's tool-mask depth, millimetres: the pivot lies on the instrument's axis, behind the
    visible clevis surface by about the wrist radius (dVRK PSM: 2.8 mm), and an active tool's axis points
    along the view ray, so the pooled window also sees the wrist in front of the pivot (measured on the
    simulator: a further 1.2-2.8 mm). 3.0, not the 4.5 that the jaw-midpoint error alone chose at 640x480
    (session 3): against the perception grade of the contact, 3.0 gains at 320x240 (needle_pickup F1 0.62 ->
    0.68, single_reveal 0.37 -> 0.44, bimanual_reveal 0.23 -> 0.30) and is even at 640x480 (docs/benchmarks.md,
    session 6). Used with ``depth_source: tool_mask``."""
    jaw_length_mm: float = 10.0
    """Pivot-to-tip length of a jaw branch, millimetres (as ``tracks2d.jaw_length_mm``); with
    ``depth_source: tool_mask`` the tips' midpoint is put this far from the base in 3D (its depth from the
    rigid-bar constraint, module docstring). 0 keeps the tool-mask depth of the tips."""
    jaw_direction: str = "away"
    """Which of the two rigid-bar solutions the tips take: ``away`` (behind the base, farther from the
    camera: the instrument enters the scene from the camera side, through a port beside the endoscope, so
    its jaws point away from it) or ``mask_depth`` (the one nearer the tips' tool-mask depth)."""
    tip_extent_mm: float = 0.8
    """How far the silhouette's far end (where ``tracks2d`` puts a tip) lies beyond the branch's tip point,
    along the bar, millimetres. The rigid-bar constraint then solves for ``jaw_length_mm + tip_extent_mm``
    and moves the tips back along the base-tip line to ``jaw_length_mm``. A branch is a box ~2.4 mm wide:
    its outline's farthest pixel from the pivot is beyond the axis end (on the simulator 4-5 px, ~0.8 mm
    at 60 px per jaw), so solving with the bare length tilts the bar towards the image plane and pulls the
    tips towards the camera. 0: the tip pixel is the tip point (the behaviour before version 5)."""
    midpoint: str = "grasp_center"
    """p^jaw: ``grasp_center`` (halfway between base and tips midpoint) or ``tips`` (tips midpoint)."""
    min_mask_coverage: float = 0.5
    """Warn when a tool's mask lies within ``mask_radius_px`` of its tracked jaw keypoints in fewer than
    this fraction of the frames (the meta's ``mask_coverage``; 0 never warns)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_mask_coverage <= 1.0:
            raise ConfigError(
                f"ToolsStereoConfig.min_mask_coverage must be in [0, 1], got {self.min_mask_coverage!r}"
            )
        if not self.d_closure_mm > 0:
            raise ConfigError(f"ToolsStereoConfig.d_closure_mm must be > 0 (mm), got {self.d_closure_mm!r}")
        if not self.hysteresis_mm >= 0:
            raise ConfigError(f"ToolsStereoConfig.hysteresis_mm must be >= 0 (mm), got {self.hysteresis_mm!r}")
        if self.window_radius_px < 0:
            raise ConfigError(f"ToolsStereoConfig.window_radius_px must be >= 0, got {self.window_radius_px!r}")
        if not self.depth_tol_mm > 0:
            raise ConfigError(f"ToolsStereoConfig.depth_tol_mm must be > 0 (mm), got {self.depth_tol_mm!r}")
        if self.depth_source not in ("tool_mask", "point"):
            raise ConfigError(
                f"ToolsStereoConfig.depth_source must be 'tool_mask' or 'point', got {self.depth_source!r}"
            )
        if self.jaw_direction not in ("away", "mask_depth"):
            raise ConfigError(
                f"ToolsStereoConfig.jaw_direction must be 'away' or 'mask_depth', got {self.jaw_direction!r}"
            )
        if self.midpoint not in ("grasp_center", "tips"):
            raise ConfigError(f"ToolsStereoConfig.midpoint must be 'grasp_center' or 'tips', got {self.midpoint!r}")
        if not self.tip_extent_mm >= 0:
            raise ConfigError(f"ToolsStereoConfig.tip_extent_mm must be >= 0 (mm), got {self.tip_extent_mm!r}")
        if not self.jaw_length_mm >= 0:
            raise ConfigError(f"ToolsStereoConfig.jaw_length_mm must be >= 0 (mm), got {self.jaw_length_mm!r}")
        if self.mask_radius_px < 1 or self.min_mask_pixels < 1:
            raise ConfigError(
                f"ToolsStereoConfig needs mask_radius_px >= 1 and min_mask_pixels >= 1, got "
                f"{self.mask_radius_px!r}, {self.min_mask_pixels!r}"
            )
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ConfigError(
                f"ToolsStereoConfig.min_valid_fraction must be in [0, 1], got {self.min_valid_fraction!r}"
            )


@register_stage
class ToolsStereo(EpisodeStage):
    """``tools: stereo``: jaw keypoints in 3D, closure g_t and midpoint p^jaw_t per tool."""

    name = "tools"
    impl = "stereo"
    version = "5"
    config_cls = ToolsStereoConfig
    inputs = ("tracks2d", "disparity", "depth", "lift3d", "prompts")
    optional_inputs = ("masks", "egomotion")
    outputs = ("jaw_points_obj_m", "jaw_midpoint_obj_m", "jaw_opening_m", "jaw_closed", "tool_visible")

    def frame_core(self, ctx: Any, inputs: Mapping[str, Arrays], frame0: Mapping[str, np.ndarray]) -> ToolsCore:
        """The causal per-frame core (:class:`ToolsCore`) in the object frame of ``lift3d.origin_world_m``."""
        n = np.asarray(frame0["tracks2d.tool_kp_uv"]).shape[0]
        return ToolsCore(ctx, self.config, np.asarray(inputs["lift3d"]["origin_world_m"], dtype=np.float64), n)

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Lift ``tracks2d.tool_kp_uv`` (T, n, 3, 2) into the object frame of ``lift3d.origin_world_m``."""
        cfg = self.config
        kp_uv = inputs["tracks2d"]["tool_kp_uv"]
        kp_vis = inputs["tracks2d"]["tool_kp_visible"]
        disp = inputs["disparity"]["disparity_px"]
        depth = inputs["depth"]["depth_m"]
        T, n = kp_uv.shape[:2]
        if disp.shape[0] != T:
            raise StageError(
                f"tracks2d has {T} frames but disparity has {disp.shape[0]}; rerun the upstream stages",
                episode=ctx.episode,
                stage=self.name,
            )
        names = _tool_names(ctx, n)
        tool_mask = inputs.get("masks", {}).get("tool_mask") if cfg.depth_source == "tool_mask" else None

        def frame(t: int) -> dict[str, np.ndarray]:
            item = {"tracks2d.tool_kp_uv": kp_uv[t], "tracks2d.tool_kp_visible": kp_vis[t],
                    "disparity.disparity_px": disp[t], "depth.depth_m": depth[t], **egomotion_frame(inputs, t)}
            if tool_mask is not None:
                item["masks.tool_mask"] = tool_mask[t]
            return item

        core = self.frame_core(ctx, inputs, frame(0)) if T else ToolsCore(ctx, cfg, np.zeros(3), n)
        pts = np.full((T, n, 3, 3), np.nan)
        ok = np.zeros((T, n, 3), dtype=bool)
        for t in range(T):
            pts[t], ok[t] = core.lift(frame(t))
        tips_ok, mid, mid_ok, opening = jaw_geometry(pts, ok, cfg.midpoint)
        closed = np.zeros((T, n), dtype=bool)
        for t in range(T):
            closed[t] = core.close(opening[t])
        covered = None
        if inputs.get("masks", {}).get("tool_mask") is not None:
            covered = tool_mask_coverage(inputs["masks"]["tool_mask"], kp_uv, radius_px=cfg.mask_radius_px)
        warnings = []
        for i in range(n):
            if not tips_ok[:, i].any():
                warnings.append(
                    f"episode {ctx.episode}: tool {names[i]!r} is never visible in 3D (both jaw tips tracked "
                    "with valid depth in no frame); it contributes no contact. Check its jaw prompts and the "
                    "tracks2d/disparity stages"
                )
        coverage = None
        if covered is not None:
            coverage = [float(covered[:, i].mean()) if T else 0.0 for i in range(n)]
            for i in range(n):
                if coverage[i] < cfg.min_mask_coverage:
                    warnings.append(
                        f"episode {ctx.episode}: tool {names[i]!r} has its mask near its tracked jaw keypoints in "
                        f"{100 * coverage[i]:.0f} % of the frames (< tools.min_mask_coverage="
                        f"{cfg.min_mask_coverage:g}); its depth and contact are weak there. Check its jaw prompts, "
                        "the masks stage (did the tool mask take something else for the instrument?) and tracks2d"
                    )
        arrays = {
            "jaw_points_obj_m": pts.astype(np.float32),
            "jaw_midpoint_obj_m": mid.astype(np.float32),
            "jaw_opening_m": opening.astype(np.float32),
            "jaw_closed": closed,
            "tool_visible": mid_ok,
        }
        meta = {
            "tools": list(names),
            "visible_fraction": [float(mid_ok[:, i].mean()) for i in range(n)],
            "closed_fraction": [float(closed[:, i].mean()) for i in range(n)],
            "mask_coverage": coverage,
        }
        return arrays, StageOutput(meta=meta, warnings=warnings)


def tool_mask_coverage(tool_mask: np.ndarray, kp_uv: np.ndarray, *, radius_px: int) -> np.ndarray:
    """Per frame and tool: does the tool's mask lie near its tracked jaw keypoints?

    ``tool_mask``: (T, H, W) uint8, bit ``i`` = tool ``i`` (the masks stage's ``tool_mask``);
    ``kp_uv``: (T, n, 3, 2) pixels, tracked keypoints (tip 1, tip 2, base), NaN when lost. Tool ``i`` is
    covered at ``t`` when its bit is set on a pixel of the ``(2 radius_px + 1)^2`` square around one of its
    tracked keypoints. Returns (T, n) bool. Frames where the tool left the view count as uncovered.
    """
    kp_uv = np.asarray(kp_uv, dtype=np.float64)
    T, n = kp_uv.shape[:2]
    out = np.zeros((T, n), dtype=bool)
    if n == 0:
        return out
    h, w = tool_mask.shape[1:]
    r = int(radius_px)
    for t in range(T):
        frame = None
        for i in range(n):
            for u, v in kp_uv[t, i]:
                if not (np.isfinite(u) and np.isfinite(v)):
                    continue
                cu, cv_ = int(np.rint(u)), int(np.rint(v))
                v0, v1, u0, u1 = max(cv_ - r, 0), min(cv_ + r + 1, h), max(cu - r, 0), min(cu + r + 1, w)
                if v0 >= v1 or u0 >= u1:
                    continue
                if frame is None:
                    frame = np.asarray(tool_mask[t])
                if np.any(frame[v0:v1, u0:u1] & np.uint8(1 << i)):
                    out[t, i] = True
                    break
    return out


def jaw_geometry(pts: np.ndarray, ok: np.ndarray, midpoint: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tips validity, jaw midpoint ``p^jaw``, its validity and the tip-to-tip opening from lifted keypoints.

    ``pts``: (..., n, 3, 3) float64 keypoints (tip 1, tip 2, base), metres, object frame; ``ok``: (..., n, 3)
    bool. Returns ``tips_ok`` (..., n), ``mid`` (..., n, 3) (NaN where invalid), ``mid_ok`` (..., n) and
    ``opening`` (..., n) metres (NaN where a tip is invalid). Element-wise over the leading axes, so one
    frame and a whole episode give the same numbers.
    """
    tips_ok = ok[..., 0] & ok[..., 1]
    tips_mid = 0.5 * (pts[..., 0, :] + pts[..., 1, :])
    if midpoint == "grasp_center":
        mid_ok = tips_ok & ok[..., 2]
        mid = np.where(mid_ok[..., None], 0.5 * (pts[..., 2, :] + tips_mid), np.nan)
    else:
        mid_ok = tips_ok
        mid = np.where(tips_ok[..., None], tips_mid, np.nan)
    opening = np.where(tips_ok, np.linalg.norm(pts[..., 0, :] - pts[..., 1, :], axis=-1), np.nan)
    return tips_ok, mid, mid_ok, opening


class ToolsCore:
    """The per-frame core of ``tools: stereo``, shared by :meth:`ToolsStereo.process` (the offline episode
    runner) and :class:`flowkit.etl.online.OnlinePerception` (frame by frame).

    :meth:`lift` is stateless; the jaw closure ``g_t`` is causal (hysteresis, hold when unmeasured), so its
    state (``closed``, (n,) bool, open at the start) lives here and :meth:`close` advances it one frame.

    Attributes:
        arrays: whole-episode outputs known after frame 0 (none for this stage).
    """

    def __init__(self, ctx: Any, config: ToolsStereoConfig, origin_world_m: np.ndarray, n_tools: int):
        self.ctx = ctx
        self.config = config
        self.origin_world_m = np.asarray(origin_world_m, dtype=np.float64)
        self.n_tools = int(n_tools)
        self.params = LiftParams(
            window_radius_px=config.window_radius_px,
            depth_tol_m=config.depth_tol_mm * 1e-3,
            min_valid_fraction=config.min_valid_fraction,
        )
        self.closed = np.zeros(self.n_tools, dtype=bool)
        self.arrays: Arrays = {}

    def lift(self, frame: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """One frame's keypoints ``tracks2d.tool_kp_uv`` (n, 3, 2) pixels -> (n, 3, 3) float64 metres, object
        frame, and (n, 3) bool validity (module docstring: tool-mask depth or per-point lifting)."""
        cfg, rect, n = self.config, self.ctx.rect, self.n_tools
        kp_uv = np.asarray(frame["tracks2d.tool_kp_uv"], dtype=np.float64)
        kp_vis = np.asarray(frame["tracks2d.tool_kp_visible"], dtype=bool)
        depth = np.asarray(frame["depth.depth_m"])
        pts = np.full((n, 3, 3), np.nan)
        ok = np.zeros((n, 3), dtype=bool)
        if cfg.depth_source == "tool_mask" and "masks.tool_mask" in frame:
            tool_mask = np.asarray(frame["masks.tool_mask"])
            for i in range(n):
                pts[i], ok[i] = _lift_on_tool_mask(
                    kp_uv[i], kp_vis[i], depth, (tool_mask >> i) & 1 > 0, rect, self.origin_world_m, cfg,
                    T_world_rect=camera_pose_world(rect, frame),
                )
            return pts, ok
        p, v = lift_points(
            kp_uv.reshape(-1, 2),
            kp_vis.reshape(-1),
            np.asarray(frame["disparity.disparity_px"]),
            depth,
            K_rect=rect.K_rect,
            baseline_m=rect.baseline_m,
            T_world_rect=camera_pose_world(rect, frame),
            origin_world_m=self.origin_world_m,
            params=self.params,
        )
        return p.reshape(n, 3, 3), v.reshape(n, 3)

    def close(self, opening_m: np.ndarray) -> np.ndarray:
        """Advance ``g`` by one frame from this frame's (n,) openings, metres; returns (n,) bool ``g_t``."""
        cfg = self.config
        self.closed = np.array([
            closure_step(bool(c), float(x), d_closure_m=cfg.d_closure_mm * 1e-3, hysteresis_m=cfg.hysteresis_mm * 1e-3)
            for c, x in zip(self.closed, np.asarray(opening_m, dtype=np.float64))
        ], dtype=bool).reshape(self.n_tools)
        return self.closed.copy()

    def step(self, frame: Mapping[str, np.ndarray]) -> Arrays:
        """One frame of the stage's per-frame outputs (``jaw_points_obj_m`` (n, 3, 3), ``jaw_midpoint_obj_m``
        (n, 3), ``jaw_opening_m`` (n,), ``jaw_closed`` (n,), ``tool_visible`` (n,)), dtypes as offline."""
        pts, ok = self.lift(frame)
        _, mid, mid_ok, opening = jaw_geometry(pts, ok, self.config.midpoint)
        closed = self.close(opening)
        return {
            "jaw_points_obj_m": pts.astype(np.float32),
            "jaw_midpoint_obj_m": mid.astype(np.float32),
            "jaw_opening_m": opening.astype(np.float32),
            "jaw_closed": closed,
            "tool_visible": mid_ok,
        }


def _lift_on_tool_mask(
    uv: np.ndarray, vis: np.ndarray, depth_m: np.ndarray, mine: np.ndarray, rect: Any, origin: np.ndarray,
    cfg: ToolsStereoConfig, *, T_world_rect: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One tool's keypoints (3, 2) pixels -> (3, 3) object-frame metres and (3,) validity (module docstring);
    ``T_world_rect``: this frame's camera pose (default ``rect.T_world_rect``, frame 0's)."""
    z = np.full(3, np.nan)
    for k in range(3):
        if vis[k] and np.all(np.isfinite(uv[k])):
            for r in (cfg.mask_radius_px, 2 * cfg.mask_radius_px):
                z[k] = _mask_median(depth_m, mine, uv[k], r, cfg.min_mask_pixels)
                if np.isfinite(z[k]):
                    break
    z[2] += cfg.base_depth_offset_mm * 1e-3
    usable = vis & np.all(np.isfinite(uv), axis=1)
    tips = [k for k in (0, 1) if usable[k]]
    if usable[2] and not np.isfinite(z[2]) and any(np.isfinite(z[k]) for k in tips):
        z[2] = np.nanmean([z[k] for k in tips])
    for k in tips:
        if not np.isfinite(z[k]):
            z[k] = z[2]
    if len(tips) == 2 and np.all(np.isfinite(z[:2])):
        z[:2] = z[:2].mean()
    ok = usable & np.isfinite(z) & (z > 0)
    out = np.full((3, 3), np.nan)
    if not ok.any():
        return out, ok
    p_rect = np.full((3, 3), np.nan)
    p_rect[ok] = backproject(uv[ok], z[ok], rect.K_rect)
    tips_ok = [k for k in (0, 1) if ok[k]]
    if cfg.jaw_length_mm > 0 and ok[2] and tips_ok:
        # The tips' midpoint is about one jaw length from the pivot: its depth from that rigid-bar
        # constraint (module docstring), the tips keep their image-plane offsets around it.
        m_uv = uv[tips_ok].mean(axis=0)
        ray = np.linalg.solve(rect.K_rect, np.array([m_uv[0], m_uv[1], 1.0]))
        ray = ray / ray[2]
        L = cfg.jaw_length_mm * 1e-3
        Le = L + cfg.tip_extent_mm * 1e-3
        z_ref = p_rect[2][2] + Le if cfg.jaw_direction == "away" else float(np.mean(z[tips_ok]))
        mid = point_on_ray_at_distance(ray, p_rect[2], Le, z_ref)
        # The visible end is tip_extent beyond the tip point along the bar: back to the tip point.
        mid = p_rect[2] + (mid - p_rect[2]) * (L / Le)
        if mid[2] > 0:
            for k in tips_ok:
                p_rect[k] = backproject(uv[k][None], np.array([mid[2]]), rect.K_rect)[0]
            p_rect[tips_ok] += mid - p_rect[tips_ok].mean(axis=0)
    T = rect.T_world_rect if T_world_rect is None else T_world_rect
    out[ok] = world_to_object(transform_points(T, p_rect[ok]), origin)
    return out, ok


def _mask_median(depth_m: np.ndarray, mask: np.ndarray, uv: np.ndarray, r: int, min_count: int) -> float:
    h, w = mask.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    sl = np.s_[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)]
    zz = np.asarray(depth_m[sl], dtype=np.float64)[mask[sl]]
    zz = zz[np.isfinite(zz) & (zz > 0)]
    return float(np.median(zz)) if zz.size >= min_count else float("nan")


def _tool_names(ctx: Any, n: int) -> tuple[str, ...]:
    prompts = getattr(ctx, "prompts", None)
    names = tuple(getattr(prompts, "tool_names", ()) or ())
    return names if len(names) == n else tuple(f"tool{i}" for i in range(n))
