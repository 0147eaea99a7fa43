"""``tracks2d``: 2D tracks of the object queries and of each tool's jaw keypoints (paper Sec. III-B).

``tracks2d: lk`` (default, CPU): frame-to-frame pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``)
with a forward-backward check. A query is *lost* when LK fails, the forward-backward error exceeds
``fb_threshold_px``, it leaves the image, the current frame's tool mask (dilated by ``tool_margin_px``,
default 0: only the mask itself) covers its new or its previous position (a tool over the object occludes
it, and LK would otherwise follow the tool), the NCC of its patch to the last one drops below
``track_ncc_min``, or its motion differs by more than ``motion_tol_px`` from the median motion of its
``neighbors`` nearest tracked queries (a tool passing beside it dragged its window; the tool mask misses
much of the tool). The stage's meta counts the losses by the first check failed (``lost_by_reason``).

Re-acquisition (``reacquire: true``): for a lost query, the queries that are visible both now and at the
frame the lost one was last seen define a local motion (over its ``neighbors`` nearest such neighbours, at
least ``min_neighbors``: least-squares affine when they spread in 2D, a similarity when they lie nearly on
a line, as along a needle, see ``affine_min_spread``; one neighbour: its translation); the lost query's
last position mapped by that motion is the prediction. With too few neighbours (every query near it lost)
and ``reacquire_static``, the prediction is its last position (no motion). It is accepted only when the
prediction is off the tools and the normalised cross-correlation (NCC) of the patch saved when it was last
seen, searched within ``search_radius_px`` of the prediction, peaks at ``>= ncc_min``; the peak (sub-pixel
by a parabola fit) is the new position. ``masked_ncc`` (off) leaves the tool-mask pixels out of every NCC.
Jaw keypoints are re-acquired the same way, predicted by the mean motion of the tool's other visible
keypoints, or by the motion of the tool mask's centroid when all three are lost.

Jaw keypoints (``jaw_detect: true``): the jaws are thin and fast, so LK alone loses the tips within a
few frames. The base (pivot, on the clevis) is tracked by LK as above, with a wider window
(``jaw_win_size_px``: a narrow one is mostly jaw branch, which swings when the jaw opens and drags the
base), and, when LK and NCC both fail or LK left it with no pixel of its tool within ``base_on_tool_px``
(dragged onto the tissue), carried by the motion of the tool mask's centroid; when the jaws are detected
closed as one elongated bar, the base is moved onto the bar's axis line (``base_on_bar``: the jaw axis
passes through the pivot, and LK drifts across it when the tool rolls). The tips are re-detected every
frame from the tool's silhouette around the base (:func:`flowkit.geometry.jaws.detect_jaw_tips`): the silhouette is the
tool's mask bit plus the weakly saturated (metal) or dark (shaft) pixels connected to the base (tissue is
strongly saturated red; other tools' pixels and, with ``jaw_object_not_metal``, the object mask's wide
parts are excluded); the search is centred on the direction from
the centroid of the tool's body (pixels 0.6-2 jaw lengths from the base) to the base, and bounded by the
projected jaw length ``fx * jaw_length_mm / z_base`` (``z_base``: median depth of the tool's pixels
around the base, when the pipeline has depth). Tips never lie on object pixels (a grasped needle is metal
too), on protrusions that touch the body, and at most ``jaw_max_reach`` jaw lengths from the base. A
motion gate (:func:`gate_tips`) keeps the previous tip offsets when a detection jumps by more than
``jaw_gate_frac`` jaw lengths, for at most ``jaw_gate_frames`` frames in a row, except an opening
(``jaw_gate_accept_opening``: two branches, one of them where a previous tip was). When no branch sticks
out of the body (closed jaws seen end-on, or buried in the grasped object), the tip is the farthest
silhouette pixel within 60 degrees of the jaw direction. Fusion: a detection replaces the LK tips (matched to the previous
tips so that tip 1 stays tip 1); without one, the LK tips stand while within reach of the base.

Outputs per frame (stacked into ``(T, ...)``), all in the left rectified image, pixels:

- ``tracks_uv``: (T, K, 2) float32, NaN when lost. ``visible``: (T, K) bool.
- ``tool_kp_uv``: (T, n_tools, 3, 2) float32, keypoints (tip 1, tip 2, base), NaN when lost.
- ``tool_kp_visible``: (T, n_tools, 3) bool.

Plugins ``tracks2d: cotracker`` (CoTracker3 offline predictor) and ``tracks2d: litetracker`` refuse with
:class:`PluginUnavailableError` when their package or checkpoint is missing.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, PluginUnavailableError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput
from flowkit.etl.stages.masks import frame_array, rectified_prompts
from flowkit.geometry.jaws import JawDetectorParams, assign_tips, detect_jaw_tips, project_onto_line


@dataclass(frozen=True, kw_only=True)
class TracksLkConfig(StageConfig):
    """Pyramidal Lucas-Kanade with forward-backward check and NCC-verified re-acquisition."""

    #: Sizes scale with the image; the error thresholds (``fb_threshold_px``, ``motion_tol_px``) do not: LK's
    #: error is a fraction of a pixel at any size (scaling them too lost more queries: docs/benchmarks.md).
    pixel_fields = ("win_size_px", "jaw_win_size_px", "patch_radius_px", "search_radius_px")

    win_size_px: int = 11
    """LK window side, pixels (odd). 11, not 15: a needle is 2-4 px wide, so a wider window is mostly the
    tissue behind it and the tool passing beside it (docs/extraction.md has the measurements)."""
    max_level: int = 3
    """LK pyramid levels above the full-resolution image."""
    fb_threshold_px: float = 1.0
    """Largest forward-backward error of a kept track, pixels."""
    tool_margin_px: int = 0
    """A query within this many pixels of a tool mask counts as occluded, pixels. 0: only a query under
    the mask is; the queries right next to the jaw are the ones whose contact Eq. (4) must see."""
    masked_ncc: bool = False
    """Leave the pixels of the tool mask (dilated by ``ncc_tool_margin_px``) out of every NCC, in the template
    (when it was taken) and in the current frame: a query next to the jaw keeps its patch comparable
    although part of the patch is covered. A comparison needs ``ncc_min_valid`` of the patch."""
    ncc_tool_margin_px: int = 1
    """Dilation of the tool mask for ``masked_ncc``, pixels (the anti-aliased edge; 2 leaves too little of
    the patch of a query 2 px from the jaw)."""
    ncc_min_valid: float = 0.5
    """Fewest fraction of the patch left for a masked NCC; below it the NCC fails, in (0, 1]."""
    motion_tol_px: float = 3.0
    """A tracked query whose frame-to-frame motion differs by more than this from the median motion of
    its ``neighbors`` nearest tracked queries (at least 3) is lost: a tool passing next to it dragged its
    LK window (the tool mask often misses part of the tool), pixels; 0 disables the check."""
    track_ncc_min: float = 0.7
    """A tracked point is lost when the NCC between its patch in the previous frame and its patch at the
    new position drops below this (catches LK being dragged by a tool edge), in [-1, 1]."""
    reacquire: bool = True
    """Re-acquire lost points (neighbour-motion prediction + NCC verification)."""
    neighbors: int = 8
    """Neighbours used for the local affine prediction of a lost query."""
    min_neighbors: int = 2
    """Fewest neighbours for a prediction (3 or more: affine map; 2: similarity; 1: their mean translation)."""
    affine_min_spread: float = 0.2
    """The neighbours' second principal spread must reach this fraction of the first for an affine
    prediction; nearly collinear neighbours (a thin needle) get a similarity instead, in [0, 1]."""
    reacquire_static: bool = True
    """A lost query with fewer than ``min_neighbors`` visible neighbours (every query near it lost, e.g.
    all of a needle under the tool) is searched for around its last-seen position (no-motion prediction),
    with the same NCC verification; false keeps such queries lost."""
    reacquire_backoff_frames: int = 4
    """After n failed re-acquisition attempts in a row, a lost query is tried again only n frames later,
    at most this many (1: every frame). Most attempts fail while the tool covers a query, and each costs an
    NCC search (~0.6 ms); a query that reappears is then found at most this many frames late."""
    patch_radius_px: int = 5
    """Half-size of the NCC template, pixels (template side 2r+1)."""
    search_radius_px: int = 4
    """NCC search half-size around the prediction, pixels."""
    ncc_min: float = 0.85
    """Smallest NCC peak accepted for re-acquisition, in [-1, 1]."""
    jaw_detect: bool = True
    """Re-detect each tool's jaw tips every frame from its silhouette (see the module docstring)."""
    jaw_length_mm: float = 10.0
    """Pivot-to-tip length of one jaw branch, millimetres (dVRK large needle driver: 10 mm); with the depth
    at the jaw base it gives the projected jaw length that bounds the tip search."""
    jaw_grey_max_saturation: int = 90
    """Pixels near the jaw base with HSV saturation (OpenCV, 0-255) at most this count as tool (metal) even
    where the tool mask misses them; tissue is strongly saturated."""
    jaw_grey_min_value: int = 40
    """Pixels darker than this (0-255) count as tool too (the black shaft)."""
    jaw_max_reach: float = 1.1
    """A detected tip lies at most this many projected jaw lengths from the base (the rendered jaw is a
    little longer than its pivot-to-tip length); farther ones are pulled back along their ray."""

    jaw_win_size_px: int = 31
    """LK window side for the jaw keypoints, pixels (odd): wider than the queries' so that the base
    follows the clevis and shaft, not the jaw branches that swing around it when the jaw opens."""
    jaw_gate_frac: float = 0.5
    """Motion gate: a detected tip farther than this many projected jaw lengths from its previous offset
    to the base is rejected and the previous offset kept; 0 disables the gate."""
    jaw_gate_frames: int = 5
    """The gate holds at most this many consecutive frames, then accepts the detection (recovers from a
    wrong lock)."""
    base_on_bar: bool = True
    """When the jaws are detected closed as one elongated bar, put the base on the bar's axis line."""
    base_on_tool_px: int = 2
    """A tracked jaw base with no pixel of its tool (mask bit, or metal/dark and not another tool) within
    this many pixels is lost (then carried by the tool mask's motion); negative disables the check."""
    jaw_object_not_metal: bool = True
    """The object mask's wide parts (those a disk of radius 0.13 jaw lengths fits in; not a thin needle)
    never join the jaw silhouette. A pale object (a tissue flap) has the low saturation of metal, so
    without this the silhouette floods over it: the body's centroid lands on the object, the distal
    direction flips onto the shaft and the tips follow it (bimanual_reveal). When no tip is left, the
    detection is retried with the object (jaws inside a flap they hold). False: only the tips avoid the
    object (the behaviour before this option)."""
    jaw_gate_accept_opening: bool = True
    """The motion gate (``jaw_gate_frac``) lets an opening through: a detection of two branches at least
    ``jaw_gate_open_frac`` jaw lengths apart that keeps one previous tip within the gate is accepted (the
    other branch swung out). False: the gate holds an opening jaw's tips closed for ``jaw_gate_frames``."""
    jaw_gate_open_frac: float = 0.3
    """Smallest tip separation, in projected jaw lengths, of a detection that ``jaw_gate_accept_opening``
    treats as an opening."""
    jaw_body_radius_frac: float = 0.13
    """Radius of the disk whose morphological opening removes the tool's body (clevis, shaft) and keeps the
    jaw branches, in projected jaw lengths (:class:`flowkit.geometry.jaws.JawDetectorParams`)."""
    jaw_half_angle_deg: float = 100.0
    """Largest angle of a tip from the distal direction, degrees (``JawDetectorParams.half_angle_deg``)."""

    def __post_init__(self) -> None:
        for n in ("win_size_px", "jaw_win_size_px"):
            if getattr(self, n) < 3 or getattr(self, n) % 2 == 0:
                raise ConfigError(f"TracksLkConfig.{n} must be odd and >= 3, got {getattr(self, n)!r}")
        if not self.jaw_gate_frac >= 0 or self.jaw_gate_frames < 0:
            raise ConfigError(
                f"TracksLkConfig needs jaw_gate_frac >= 0 and jaw_gate_frames >= 0, got {self.jaw_gate_frac!r}, "
                f"{self.jaw_gate_frames!r}"
            )
        for n in ("max_level", "tool_margin_px", "search_radius_px", "motion_tol_px", "ncc_tool_margin_px"):
            if getattr(self, n) < 0:
                raise ConfigError(f"TracksLkConfig.{n} must be >= 0, got {getattr(self, n)!r}")
        if not self.fb_threshold_px > 0:
            raise ConfigError(f"TracksLkConfig.fb_threshold_px must be > 0, got {self.fb_threshold_px!r}")
        if self.min_neighbors < 1 or self.neighbors < self.min_neighbors:
            raise ConfigError(
                f"TracksLkConfig needs 1 <= min_neighbors <= neighbors, got min_neighbors={self.min_neighbors!r}, "
                f"neighbors={self.neighbors!r}"
            )
        if not 0.0 < self.ncc_min_valid <= 1.0:
            raise ConfigError(f"TracksLkConfig.ncc_min_valid must be in (0, 1], got {self.ncc_min_valid!r}")
        if not 0.0 <= self.affine_min_spread <= 1.0:
            raise ConfigError(f"TracksLkConfig.affine_min_spread must be in [0, 1], got {self.affine_min_spread!r}")
        if self.patch_radius_px < 1:
            raise ConfigError(f"TracksLkConfig.patch_radius_px must be >= 1, got {self.patch_radius_px!r}")
        if self.reacquire_backoff_frames < 1:
            raise ConfigError("TracksLkConfig.reacquire_backoff_frames must be >= 1 (1 retries every frame), "
                              f"got {self.reacquire_backoff_frames!r}")
        if not 0 < self.jaw_body_radius_frac < 1:
            raise ConfigError(f"TracksLkConfig.jaw_body_radius_frac must be in (0, 1), got {self.jaw_body_radius_frac!r}")
        if not 0 < self.jaw_half_angle_deg <= 180:
            raise ConfigError(f"TracksLkConfig.jaw_half_angle_deg must be in (0, 180], got {self.jaw_half_angle_deg!r}")
        if not self.jaw_gate_open_frac >= 0:
            raise ConfigError(f"TracksLkConfig.jaw_gate_open_frac must be >= 0, got {self.jaw_gate_open_frac!r}")
        if not self.jaw_max_reach > 0:
            raise ConfigError(f"TracksLkConfig.jaw_max_reach must be > 0, got {self.jaw_max_reach!r}")
        if not self.jaw_length_mm > 0:
            raise ConfigError(f"TracksLkConfig.jaw_length_mm must be > 0 (mm), got {self.jaw_length_mm!r}")
        for n in ("jaw_grey_max_saturation", "jaw_grey_min_value"):
            if not 0 <= getattr(self, n) <= 255:
                raise ConfigError(f"TracksLkConfig.{n} must be in [0, 255], got {getattr(self, n)!r}")
        for n in ("ncc_min", "track_ncc_min"):
            if not -1.0 <= getattr(self, n) <= 1.0:
                raise ConfigError(f"TracksLkConfig.{n} must be in [-1, 1], got {getattr(self, n)!r}")


class _PointSet:
    """Tracking state of M points: history of positions, visibility and last-seen templates."""

    def __init__(self, uv0: np.ndarray, visible0: np.ndarray, gray0: np.ndarray, patch: int):
        self.patch = patch
        self.uv = np.where(visible0[:, None], uv0, np.nan).astype(np.float64)
        self.visible = visible0.copy()
        self.history_uv = [self.uv.copy()]
        self.last_seen = np.where(visible0, 0, -1)
        self.last_uv = self.uv.copy()
        self.templates: list[np.ndarray | None] = [None] * len(uv0)
        self.fails = np.zeros(len(uv0), dtype=np.int64)  # failed re-acquisition attempts in a row
        self.next_try = np.zeros(len(uv0), dtype=np.int64)  # first frame of the next attempt
        # Per template, the pixels not covered by a tool when it was taken (None: all of them).
        self.template_valid: list[np.ndarray | None] = [None] * len(uv0)
        for k in np.flatnonzero(visible0):
            self.templates[k] = _patch(gray0, self.uv[k], patch)

    def commit(self, gray: np.ndarray, t: int, occluder: np.ndarray | None = None) -> None:
        """Record frame ``t``; refresh last-seen positions and templates of the visible points.

        ``occluder``: (H, W) float32, 1 on tool pixels (masked NCC), or None."""
        self.uv[~self.visible] = np.nan
        self.history_uv.append(self.uv.copy())
        vis = np.flatnonzero(self.visible)
        self.last_seen[vis] = t
        self.last_uv[vis] = self.uv[vis]
        for k in vis:
            self.templates[k] = _patch(gray, self.uv[k], self.patch)
            self.template_valid[k] = None if occluder is None else _patch(occluder, self.uv[k], self.patch) < 0.5


#: Checks of :meth:`TracksLk._step`, in order; a lost query counts under the first it fails.
_LOSS_REASONS = ("lk_status", "forward_backward", "left_image", "tool_mask", "track_ncc", "neighbour_motion")


def _patch(gray: np.ndarray, uv: np.ndarray, r: int) -> np.ndarray:
    return cv2.getRectSubPix(gray, (2 * r + 1, 2 * r + 1), (float(uv[0]), float(uv[1]))).astype(np.float32)


def _inside(uv: np.ndarray, w: int, h: int, margin: float = 0.0) -> np.ndarray:
    return (
        np.all(np.isfinite(uv), axis=-1)
        & (uv[..., 0] >= margin)
        & (uv[..., 0] <= w - 1 - margin)
        & (uv[..., 1] >= margin)
        & (uv[..., 1] <= h - 1 - margin)
    )


def _in_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """True where the pixel nearest ``uv`` is set in ``mask``; False for NaN / outside."""
    h, w = mask.shape
    out = np.zeros(uv.shape[0], dtype=bool)
    ok = _inside(uv, w, h, -0.5)
    if np.any(ok):
        ui = np.clip(np.rint(uv[ok, 0]).astype(np.int64), 0, w - 1)
        vi = np.clip(np.rint(uv[ok, 1]).astype(np.int64), 0, h - 1)
        out[ok] = mask[vi, ui]
    return out


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two equal-size patches; 1.0 when both are flat."""
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    if den < 1e-6:
        return 1.0 if float((a * a).sum() + (b * b).sum()) < 1e-6 else 0.0
    return float((a * b).sum() / den)


def _ncc_masked(a: np.ndarray, b: np.ndarray, valid: np.ndarray, min_valid: float) -> float:
    """:func:`_ncc` over the ``valid`` pixels only; -1 when fewer than ``min_valid`` of them are valid."""
    if valid.mean() < min_valid:
        return -1.0
    return _ncc(a[valid], b[valid])


def _ncc_search_masked(
    gray: np.ndarray, template: np.ndarray, valid: np.ndarray | None, occluder: np.ndarray, center: np.ndarray,
    s: int, min_valid: float,
) -> tuple[np.ndarray, float]:
    """:func:`_ncc_search` over one set of template pixels: those ``valid`` (not covered when it was taken)
    and not on ``occluder`` (H, W) float32 (1 on tools) in the patch at ``center`` now. The same pixels at
    every offset, so that the count of usable pixels cannot pull the peak away from the tool; with fewer
    than ``min_valid`` of the template usable, the score is -1. Falls back to the unmasked search when
    nothing is covered."""
    r = template.shape[0] // 2
    side = 2 * (r + s) + 1
    cx, cy = float(center[0]), float(center[1])
    use = cv2.getRectSubPix(occluder, template.shape[::-1], (cx, cy)) < 0.5
    if valid is not None:
        use &= valid
    if use.all():
        return _ncc_search(gray, template, center, s)
    if use.mean() < min_valid or float(template[use].std()) < 1e-3:
        return center, -1.0
    window = cv2.getRectSubPix(gray, (side, side), (cx, cy)).astype(np.float32)
    n = 2 * s + 1
    win = np.lib.stride_tricks.sliding_window_view(window, template.shape)[..., use]  # (n, n, P)
    t = template[use] - template[use].mean()
    wa = win - win.mean(axis=-1, keepdims=True)
    den = np.sqrt(float((t * t).sum()) * (wa * wa).sum(axis=-1))
    scores = np.where(den > 1e-6, (wa @ t) / np.maximum(den, 1e-12), -1.0)
    iy, ix = np.unravel_index(int(np.argmax(scores)), scores.shape)
    best = float(scores[iy, ix])

    def parabola(a: float, b: float, c: float) -> float:
        den = a - 2 * b + c
        return 0.0 if abs(den) < 1e-9 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    dx = parabola(scores[iy, ix - 1], best, scores[iy, ix + 1]) if 0 < ix < n - 1 else 0.0
    dy = parabola(scores[iy - 1, ix], best, scores[iy + 1, ix]) if 0 < iy < n - 1 else 0.0
    return center + np.array([ix - s + dx, iy - s + dy]), best


def _ncc_search(gray: np.ndarray, template: np.ndarray, center: np.ndarray, s: int) -> tuple[np.ndarray, float]:
    """Best NCC match of ``template`` within ``s`` px of ``center``; (uv, score), sub-pixel."""
    r = template.shape[0] // 2
    if float(template.std()) < 1e-3:
        return center, -1.0  # textureless: NCC undefined, never re-acquire from it
    side = 2 * (r + s) + 1
    window = cv2.getRectSubPix(gray, (side, side), (float(center[0]), float(center[1]))).astype(np.float32)
    scores = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)  # (2s+1, 2s+1)
    iy, ix = np.unravel_index(int(np.argmax(scores)), scores.shape)
    best = float(scores[iy, ix])

    def parabola(a: float, b: float, c: float) -> float:
        den = a - 2 * b + c
        return 0.0 if abs(den) < 1e-9 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    dx = parabola(scores[iy, ix - 1], best, scores[iy, ix + 1]) if 0 < ix < scores.shape[1] - 1 else 0.0
    dy = parabola(scores[iy - 1, ix], best, scores[iy + 1, ix]) if 0 < iy < scores.shape[0] - 1 else 0.0
    return center + np.array([ix - s + dx, iy - s + dy]), best


@register_stage
class TracksLk(FrameStage):
    """``tracks2d: lk``: LK + forward-backward check, tool-occlusion loss, NCC-verified re-acquisition."""

    name = "tracks2d"
    impl = "lk"
    version = "6"
    config_cls = TracksLkConfig
    inputs = ("frames", "masks", "queries", "prompts")
    optional_inputs = ("depth",)
    outputs = ("tracks_uv", "visible", "tool_kp_uv", "tool_kp_visible")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Track ``queries.queries_uv`` (K, 2) and the prompts' jaw keypoints through ``frames``."""
        prompts = rectified_prompts(ctx, self.name)
        queries = np.asarray(inputs["queries"]["queries_uv"], dtype=np.float64).reshape(-1, 2)
        if queries.shape[0] == 0:
            raise StageError("queries.queries_uv is empty; rerun the queries stage", episode=ctx.episode, stage=self.name)
        tool_kp0 = np.stack([t.keypoints() for t in prompts.tools]) if prompts.tools else np.zeros((0, 3, 2))
        self._all_lost: list[int] = []
        self._reacquired = 0
        self._lost_events = 0
        self._lost_by = dict.fromkeys(_LOSS_REASONS, 0)
        self._num_frames = 0
        self._kp_never: list[str] = []
        self._jaw_detected = 0
        return self._run(ctx, inputs, frames, queries, tool_kp0, prompts.tool_names)

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Warnings naming the episode for frames where every query is lost."""
        warnings = []
        if self._all_lost:
            runs = _runs(self._all_lost)
            warnings.append(
                f"episode {ctx.episode}: every query is lost at frames {runs} (tool occlusion or tracking "
                "failure); those frames have no flow or contact evidence"
            )
        meta = {"lost_events": self._lost_events, "lost_by_reason": dict(self._lost_by), "reacquired": self._reacquired,
                "frames": self._num_frames, "jaw_detections": self._jaw_detected}
        return {}, StageOutput(meta=meta, warnings=warnings)

    def _run(
        self,
        ctx: Any,
        inputs: Mapping[str, Arrays],
        frames: Iterator[Arrays],
        queries: np.ndarray,
        tool_kp0: np.ndarray,
        tool_names: tuple[str, ...],
    ) -> Iterator[Arrays]:
        cfg = self.config
        n_tools = tool_kp0.shape[0]
        lk = {
            "winSize": (cfg.win_size_px, cfg.win_size_px),
            "maxLevel": cfg.max_level,
            "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
        }
        lk_kp = {**lk, "winSize": (cfg.jaw_win_size_px, cfg.jaw_win_size_px)}
        kernel = cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * cfg.tool_margin_px + 1, 2 * cfg.tool_margin_px + 1)
        )
        prev = None
        q = kp = None
        centroids: list[np.ndarray] = []  # per frame (n_tools, 2) tool-mask centroids, NaN when absent
        for t, item in enumerate(frames):
            gray = cv2.cvtColor(np.asarray(item["left"]), cv2.COLOR_RGB2GRAY)
            h, w = gray.shape
            tool_bits = frame_array(item, inputs, "masks", "tool_mask", t)
            tools_any = tool_bits > 0
            tools_near = cv2.dilate(tools_any.astype(np.uint8), kernel) > 0 if cfg.tool_margin_px else tools_any
            centroids.append(_centroids(tool_bits, n_tools))
            tools_ncc = None
            if cfg.masked_ncc:
                r = cfg.ncc_tool_margin_px
                k_ncc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                tools_ncc = (cv2.dilate(tools_any.astype(np.uint8), k_ncc) if r else tools_any.astype(np.uint8)).astype(np.float32)
            if t == 0:
                vis0 = _inside(queries, w, h, -0.5) & ~_in_mask(tools_near, queries)
                if not vis0.any():
                    raise StageError(
                        "every query is covered by a tool or outside the image at frame 0; rerun queries "
                        "with the tool masks, or move the prompts",
                        episode=ctx.episode,
                        stage=self.name,
                    )
                q = _PointSet(queries, vis0, gray, cfg.patch_radius_px)
                if tools_ncc is not None:
                    for k in np.flatnonzero(vis0):
                        q.template_valid[k] = _patch(tools_ncc, q.uv[k], cfg.patch_radius_px) < 0.5
                kp_flat = tool_kp0.reshape(-1, 2)
                kp = _PointSet(kp_flat, _inside(kp_flat, w, h, -0.5), gray, cfg.patch_radius_px)
                jaws = _JawState(tool_kp0, centroids[0])
            else:
                self._step(prev, gray, q, lk, occluder=tools_near, ncc_occluder=tools_ncc)
                self._step(prev, gray, kp, lk_kp, occluder=None)
                if cfg.reacquire:
                    self._reacquire_queries(gray, q, tools_near, tools_ncc)
                    self._reacquire_keypoints(gray, kp, n_tools, centroids)
                if cfg.jaw_detect and n_tools:
                    obj = _optional_frame(item, inputs, "masks", "object_mask", t)
                    obj = obj > 0 if obj is not None else np.zeros((h, w), dtype=bool)
                    depth = _optional_frame(item, inputs, "depth", "depth_m", t)
                    self._detect_jaws(ctx, np.asarray(item["left"]), tool_bits, obj, depth, kp, jaws, centroids)
                q.commit(gray, t, tools_ncc)
                kp.commit(gray, t)
            if not q.visible.any():
                self._all_lost.append(t)
            prev = gray
            self._num_frames += 1
            yield {
                "tracks_uv": q.uv.astype(np.float32),
                "visible": q.visible.copy(),
                "tool_kp_uv": kp.uv.reshape(n_tools, 3, 2).astype(np.float32),
                "tool_kp_visible": kp.visible.reshape(n_tools, 3).copy(),
            }

    def _step(
        self, prev: np.ndarray, gray: np.ndarray, ps: _PointSet, lk: dict, *, occluder: np.ndarray | None,
        ncc_occluder: np.ndarray | None = None,
    ) -> None:
        """LK prev -> gray for the visible points of ``ps`` with the forward-backward check."""
        idx = np.flatnonzero(ps.visible)
        if idx.size == 0:
            return
        h, w = gray.shape
        p0 = ps.uv[idx].astype(np.float32).reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, None, **lk)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        # Each check in order; a lost point is counted under the first one it fails (meta lost_by_reason).
        checks = {
            "lk_status": (st1.ravel() == 1) & (st2.ravel() == 1),
            "forward_backward": fb <= self.config.fb_threshold_px,
            "left_image": _inside(p1, w, h),
        }
        if occluder is not None:
            # Occluded when the tool now covers the new position, or the old one: a tool sliding over a
            # point drags LK along with it, so the new position alone is not enough.
            checks["tool_mask"] = ~_in_mask(occluder, p1) & ~_in_mask(occluder, ps.uv[idx])
        ok = np.logical_and.reduce(list(checks.values()))
        ncc_ok = np.ones_like(ok)
        for j in np.flatnonzero(ok):
            tmpl = ps.templates[idx[j]]
            if tmpl is None:
                continue
            if ncc_occluder is not None:
                valid = _patch(ncc_occluder, p1[j], ps.patch) < 0.5
                tv = ps.template_valid[idx[j]]
                score = _ncc_masked(tmpl, _patch(gray, p1[j], ps.patch), valid if tv is None else valid & tv,
                                    self.config.ncc_min_valid)
            else:
                score = _ncc(tmpl, _patch(gray, p1[j], ps.patch))
            if score < self.config.track_ncc_min:
                ncc_ok[j] = False
        checks["track_ncc"] = ncc_ok
        ok &= ncc_ok
        if occluder is not None and self.config.motion_tol_px > 0:
            checks["neighbour_motion"] = _motion_consistent(
                ps.uv[idx], p1, ok, self.config.neighbors, self.config.motion_tol_px
            )
            ok &= checks["neighbour_motion"]
        ps.uv[idx] = np.where(ok[:, None], p1, np.nan)
        lost = idx[~ok]
        ps.visible[lost] = False
        if occluder is not None:
            self._lost_events += int(lost.size)
            failed = ~ok
            for reason, passed in checks.items():
                self._lost_by[reason] += int((failed & ~passed).sum())
                failed &= passed

    def _verify(
        self, gray: np.ndarray, ps: _PointSet, k: int, pred: np.ndarray, occluder: np.ndarray | None,
        ncc_occluder: np.ndarray | None = None,
    ) -> None:
        cfg = self.config
        h, w = gray.shape
        tmpl = ps.templates[k]
        margin = cfg.patch_radius_px + cfg.search_radius_px
        if tmpl is None or not _inside(pred[None], w, h, margin)[0]:
            return
        if occluder is not None and _in_mask(occluder, pred[None])[0]:
            return
        if ncc_occluder is not None:
            if float(tmpl.std()) < 1e-3:
                return  # textureless: never re-acquire from it
            uv, score = _ncc_search_masked(gray, tmpl, ps.template_valid[k], ncc_occluder, pred, cfg.search_radius_px,
                                           cfg.ncc_min_valid)
        else:
            uv, score = _ncc_search(gray, tmpl, pred, cfg.search_radius_px)
        if score < cfg.ncc_min or not _inside(uv[None], w, h)[0]:
            return
        if occluder is not None and _in_mask(occluder, uv[None])[0]:
            return
        ps.uv[k] = uv
        ps.visible[k] = True
        self._reacquired += int(occluder is not None)

    def _reacquire_queries(
        self, gray: np.ndarray, q: _PointSet, tools_near: np.ndarray, tools_ncc: np.ndarray | None = None
    ) -> None:
        cfg = self.config
        t = len(q.history_uv)  # the frame being tracked (its positions are committed after this)
        q.fails[q.visible] = 0
        lost = np.flatnonzero(~q.visible & (q.last_seen >= 0) & (q.next_try <= t))
        for k in lost:
            then = q.history_uv[q.last_seen[k]]
            both = np.flatnonzero(q.visible & np.all(np.isfinite(then), axis=1))
            both = both[both != k]
            if both.size >= cfg.min_neighbors:
                d = np.linalg.norm(then[both] - q.last_uv[k], axis=1)
                nb = both[np.argsort(d, kind="stable")[: cfg.neighbors]]
                pred = _predict_affine(then[nb], q.uv[nb], q.last_uv[k], cfg.affine_min_spread)
            elif cfg.reacquire_static:
                pred = q.last_uv[k]  # nothing visible to predict from: assume it has not moved
            else:
                continue
            self._verify(gray, q, k, pred, tools_near, tools_ncc)
            if not q.visible[k]:
                q.fails[k] += 1
                q.next_try[k] = t + min(int(q.fails[k]), cfg.reacquire_backoff_frames)

    def _reacquire_keypoints(self, gray: np.ndarray, kp: _PointSet, n_tools: int, centroids: list[np.ndarray]) -> None:
        for i in range(n_tools):
            sl = np.arange(3 * i, 3 * i + 3)
            for k in sl[~kp.visible[sl] & (kp.last_seen[sl] >= 0)]:
                then = kp.history_uv[kp.last_seen[k]]
                others = [j for j in sl if j != k and kp.visible[j] and np.all(np.isfinite(then[j]))]
                if others:
                    shift = np.mean([kp.uv[j] - then[j] for j in others], axis=0)
                else:
                    c_then, c_now = centroids[kp.last_seen[k]][i], centroids[-1][i]
                    if not (np.all(np.isfinite(c_then)) and np.all(np.isfinite(c_now))):
                        continue
                    shift = c_now - c_then
                self._verify(gray, kp, k, kp.last_uv[k] + shift, None)


    def _detect_jaws(
        self,
        ctx: Any,
        rgb: np.ndarray,
        tool_bits: np.ndarray,
        obj: np.ndarray,
        depth_m: np.ndarray | None,
        kp: _PointSet,
        jaws: "_JawState",
        centroids: list[np.ndarray],
    ) -> None:
        """Fuse LK with per-frame silhouette detection of each tool's jaw tips (module docstring)."""
        cfg = self.config
        h, w = tool_bits.shape
        fx = float(ctx.rect.K_rect[0, 0])
        for i in range(len(jaws.length_px)):
            b, tips = 3 * i + 2, [3 * i, 3 * i + 1]
            mine = (tool_bits & np.uint8(1 << i)) > 0
            if not mine.any():
                continue
            others_all = (tool_bits & ~np.uint8(1 << i)) > 0
            if kp.visible[b] and not _on_tool(rgb, mine, others_all, kp.uv[b], cfg):
                # LK dragged the base off the textureless clevis onto the tissue: treat it as lost.
                kp.visible[b] = False
                kp.uv[b] = np.nan
            if not kp.visible[b] and kp.last_seen[b] >= 0:
                # Base lost by LK and NCC: carry it with the tool mask's motion while the mask is there.
                c_then, c_now = centroids[kp.last_seen[b]][i], centroids[-1][i]
                if np.all(np.isfinite(c_then)) and np.all(np.isfinite(c_now)):
                    pred = kp.last_uv[b] + (c_now - c_then)
                    if _inside(pred[None], w, h)[0] and _near_mask(mine, pred, jaws.length_px[i]):
                        kp.uv[b] = pred
                        kp.visible[b] = True
            if not kp.visible[b]:
                continue
            base = kp.uv[b]
            L = jaws.length_px[i]
            if depth_m is not None:
                z = _median_near(depth_m, mine, base, max(4, int(0.3 * L)))
                if np.isfinite(z) and z > 0:
                    L = jaws.length_px[i] = fx * cfg.jaw_length_mm * 1e-3 / z
            # Everything below works on a crop around the base (speed): 2.5 jaw lengths each way.
            R = int(np.ceil(2.5 * L)) + 2
            u0, v0 = max(int(base[0]) - R, 0), max(int(base[1]) - R, 0)
            crop = np.s_[v0:min(int(base[1]) + R + 1, h), u0:min(int(base[0]) + R + 1, w)]
            off = np.array([u0, v0], dtype=np.float64)
            # A grasped needle is metal too: object pixels (and their outline) are never jaw tips.
            near_obj = cv2.dilate(obj[crop].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            mine_c = mine[crop]
            others = (tool_bits[crop] & ~np.uint8(1 << i)) > 0
            pred = base + jaws.tips_rel[i]
            cand = None
            # Without the object's wide parts first; when that finds no tip at all (the jaws inside a
            # grasped flap that the object mask covers), once more with them, as before that option.
            for drop_object in (True, False) if cfg.jaw_object_not_metal else (False,):
                sil = _jaw_silhouette(rgb[crop], mine_c, others, obj[crop], base - off, L, cfg, drop_object=drop_object)
                # The jaws point away from the tool's body (clevis, shaft): the search half-space is centred
                # on the direction from the body's centroid to the base, which needs no history.
                away = _away_from_body(sil, base - off, L)
                ref = away if away is not None else jaws.distal_dir[i]
                det = detect_jaw_tips(
                    sil, base - off, ref, length_px=L, exclude=near_obj & ~mine_c,
                    params=JawDetectorParams(
                        body_radius_frac=cfg.jaw_body_radius_frac, half_angle_deg=cfg.jaw_half_angle_deg
                    ),
                )
                if det is not None:
                    cand = assign_tips(det.tips_uv + off, pred)
                    if cfg.base_on_bar and det.bar_axis is not None:
                        # Closed jaws are one bar along the jaw axis, which passes through the pivot: move
                        # the base onto the bar's line (LK drifts across it when the tool rolls).
                        base = kp.uv[b] = project_onto_line(
                            base, det.bar_axis[0] + off, det.bar_axis[1], max_shift=0.5 * L
                        )
                else:
                    # No branch sticks out of the body (closed jaws pointing at the camera, or buried in a
                    # grasped object): the tip is the tool's farthest pixel in a narrow cone along the jaw.
                    tip = _farthest_in_cone(_connected_to(sil & ~near_obj, base - off, L), base - off, ref, L)
                    if tip is not None:
                        cand = np.stack([tip, tip]) + off
                if cand is not None:
                    break
            if cand is None:
                # Fusion: without a detection the LK tips stand while they stay within reach of the base.
                for k in tips:
                    if kp.visible[k] and np.linalg.norm(kp.uv[k] - base) > cfg.jaw_max_reach * L:
                        kp.visible[k] = False
                        kp.uv[k] = np.nan
                continue
            # A branch is at most one jaw length long in the image: a tip beyond that ran along a grasped
            # object the object mask missed; pull it back onto the jaw.
            rel = cand - base
            r = np.linalg.norm(rel, axis=1, keepdims=True)
            cand = base + rel * np.minimum(1.0, cfg.jaw_max_reach * L / np.maximum(r, 1e-9))
            # Motion gate: a tip that jumps relative to the base (to the far end of a grasped needle, a body
            # corner) is held at its previous offset, for at most jaw_gate_frames frames in a row.
            rel, jaws.held[i] = gate_tips(
                cand - base, jaws.tips_rel[i], int(jaws.held[i]), gate_px=cfg.jaw_gate_frac * L,
                max_held=cfg.jaw_gate_frames, accept_opening=cfg.jaw_gate_accept_opening and det is not None
                and det.open, open_min_px=cfg.jaw_gate_open_frac * L,
            )
            cand = base + rel
            kp.uv[tips] = cand
            kp.visible[tips] = True
            mid = cand.mean(axis=0) - base
            n_mid = float(np.hypot(*mid))
            if n_mid > 0.25 * L:
                jaws.distal_dir[i] = mid / n_mid
            jaws.tips_rel[i] = cand - base
            self._jaw_detected += 1


def gate_tips(
    rel: np.ndarray, prev_rel: np.ndarray, held: int, *, gate_px: float, max_held: int, accept_opening: bool = False,
    open_min_px: float = 0.0,
) -> tuple[np.ndarray, int]:
    """Motion gate on one tool's detected tips, offsets from the base (2, 2) pixels.

    A detection whose tip moved more than ``gate_px`` from ``prev_rel`` is rejected and ``prev_rel`` kept,
    unless the gate already held ``max_held`` consecutive frames (``held``). ``gate_px <= 0`` or a NaN
    ``prev_rel`` accepts. With ``accept_opening``, an open detection (tips at least ``open_min_px`` apart)
    that keeps one of the previous tips within ``gate_px`` is accepted too: a jaw that opens swings one
    branch away by up to its whole length in one or two frames, which the gate would otherwise hold for
    ``max_held`` frames. Returns (offsets (2, 2), new ``held`` count).
    """
    if gate_px <= 0 or not np.all(np.isfinite(prev_rel)):
        return rel, 0
    jump = float(np.max(np.linalg.norm(rel - prev_rel, axis=1)))
    if jump > gate_px and accept_opening and float(np.linalg.norm(rel[0] - rel[1])) >= open_min_px:
        # Each detected tip against the nearest previous tip: one of them must have stayed.
        stay = np.linalg.norm(rel[:, None, :] - prev_rel[None, :, :], axis=-1).min(axis=1)
        if float(stay.min()) <= gate_px:
            return rel, 0
    if jump > gate_px and held < max_held:
        return prev_rel.copy(), held + 1
    return rel, 0


def _on_tool(rgb: np.ndarray, mine: np.ndarray, others: np.ndarray, uv: np.ndarray, cfg: TracksLkConfig) -> bool:
    """Whether a pixel within ``cfg.base_on_tool_px`` of ``uv`` is this tool's: its mask bit, or metal/dark
    and not another tool's (the mask often misses the clevis and the shaft, tissue is saturated)."""
    if cfg.base_on_tool_px < 0:
        return True
    h, w = mine.shape
    r = cfg.base_on_tool_px
    u, v = int(round(uv[0])), int(round(uv[1]))
    sl = np.s_[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)]
    if mine[sl].any():
        return True
    patch = np.ascontiguousarray(rgb[sl])
    if patch.size == 0:
        return False
    hsv = cv2.cvtColor(patch, cv2.COLOR_RGB2HSV)
    metal = (hsv[..., 1] <= cfg.jaw_grey_max_saturation) | (hsv[..., 2] < cfg.jaw_grey_min_value)
    return bool((metal & ~others[sl]).any())


def _jaw_silhouette(
    rgb: np.ndarray, mine: np.ndarray, others: np.ndarray, obj: np.ndarray, base: np.ndarray, length_px: float,
    cfg: TracksLkConfig, *, drop_object: bool = True,
) -> np.ndarray:
    """One tool's silhouette around its ``base`` (module docstring): its mask bit plus the pixels that are
    not tissue-coloured (metal grey/white, or the dark shaft), not another tool's and, with
    ``cfg.jaw_object_not_metal`` and ``drop_object``, not in the object's wide parts, connected to the
    base. All (H, W) arrays of one crop."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    grey = (hsv[..., 1] <= cfg.jaw_grey_max_saturation) | (hsv[..., 2] < cfg.jaw_grey_min_value)
    grey &= ~others
    if cfg.jaw_object_not_metal and drop_object and obj.any():
        # Only the object's wide parts: a thin grasped needle cannot pass for the tool's body, and its
        # pixels next to the jaws help the body's outline; a pale flap can.
        r = max(1, int(round(0.13 * length_px)))
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
        grey &= ~(cv2.morphologyEx(obj.astype(np.uint8), cv2.MORPH_OPEN, disk) > 0)
    return _jaw_mask(mine, grey, base, 2.0 * length_px)


def _connected_to(mask: np.ndarray, base: np.ndarray, length_px: float) -> np.ndarray:
    """The pixels of ``mask`` connected to its pixels within a quarter jaw length of ``base``."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    seed = np.zeros(mask.shape, np.uint8)
    cv2.circle(seed, (int(round(base[0])), int(round(base[1]))), max(2, int(0.25 * length_px)), 1, -1)
    ids = np.unique(labels[(seed > 0) & mask])
    return np.isin(labels, ids[ids > 0])


def _pixels_around(mask: np.ndarray, base: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (n, 2) from ``base`` of the ``mask`` pixels in the square of half-size ``R`` around it, and
    their distances (n,), pixels."""
    h, w = mask.shape
    u, v = int(round(base[0])), int(round(base[1]))
    u0, v0 = max(u - R, 0), max(v - R, 0)
    vs, us = np.nonzero(mask[v0:min(v + R + 1, h), u0:min(u + R + 1, w)])
    rel = np.stack([us + u0 - base[0], vs + v0 - base[1]], axis=1).astype(np.float64)
    return rel, np.hypot(rel[:, 0], rel[:, 1])


def _away_from_body(mine: np.ndarray, base: np.ndarray, length_px: float) -> np.ndarray | None:
    """Unit vector to ``base`` from the centroid of the tool's pixels 0.6 to 2 jaw lengths from it."""
    R = int(np.ceil(2.0 * length_px))
    rel, r = _pixels_around(mine, base, R)
    rel = rel[(r >= 0.6 * length_px) & (r <= R)]  # the clevis around the base is symmetric: skip it
    if rel.shape[0] < 10:
        return None
    d = -rel.mean(axis=0)
    n = float(np.hypot(*d))
    return d / n if n > 0.1 * length_px else None


def _farthest_in_cone(mask: np.ndarray, base: np.ndarray, d: np.ndarray, length_px: float) -> np.ndarray | None:
    """Mean of the farthest few ``mask`` pixels from ``base`` within 60 degrees of ``d`` and 1.2 lengths."""
    rel, r = _pixels_around(mask, base, int(np.ceil(1.2 * length_px)))
    ok = (r <= 1.2 * length_px) & (rel @ d >= np.cos(np.radians(60.0)) * r) & (r >= 0.2 * length_px)
    if int(ok.sum()) < 3:
        return None
    rel, r = rel[ok], r[ok]
    return base + rel[r >= r.max() - 1.5].mean(axis=0)


class _JawState:
    """Per tool: projected jaw length (pixels), distal direction and tip offsets from the base."""

    def __init__(self, tool_kp0: np.ndarray, centroid0: np.ndarray):
        n = tool_kp0.shape[0]
        self.length_px = np.zeros(n)
        self.distal_dir = np.zeros((n, 2))
        self.tips_rel = np.zeros((n, 2, 2))
        self.held = np.zeros(n, dtype=int)  # consecutive frames the motion gate held the tips
        for i in range(n):
            base, mid = tool_kp0[i, 2], tool_kp0[i, :2].mean(axis=0)
            d = mid - base
            if not np.hypot(*d) > 1.0 and np.all(np.isfinite(centroid0[i])):
                d = base - centroid0[i]  # tips on the base: distal = away from the tool's body
            self.distal_dir[i] = d / max(float(np.hypot(*d)), 1e-9)
            self.length_px[i] = max(float(np.hypot(*(mid - base))), 10.0)
            self.tips_rel[i] = tool_kp0[i, :2] - base


def _optional_frame(item: Mapping[str, Any], inputs: Mapping[str, Arrays], slot: str, name: str, t: int) -> np.ndarray | None:
    """Frame ``t`` of ``<slot>.<name>`` like :func:`frame_array`, or None when the pipeline lacks it."""
    key = f"{slot}.{name}"
    if key in item:
        return np.asarray(item[key])
    try:
        return np.asarray(inputs[slot][name][t])
    except (KeyError, IndexError, TypeError):
        return None


def _near_mask(mask: np.ndarray, uv: np.ndarray, r: float) -> bool:
    h, w = mask.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    r = int(np.ceil(r))
    return bool(mask[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)].any())


def _median_near(depth_m: np.ndarray, mask: np.ndarray, uv: np.ndarray, r: int) -> float:
    """Median valid depth of ``mask`` pixels within a (2r+1)^2 window around ``uv``; NaN when none."""
    h, w = mask.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    sl = np.s_[max(v - r, 0):min(v + r + 1, h), max(u - r, 0):min(u + r + 1, w)]
    z = np.asarray(depth_m[sl], dtype=np.float64)[mask[sl]]
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) if z.size else float("nan")


def _jaw_mask(mine: np.ndarray, grey: np.ndarray, base: np.ndarray, length_px: float) -> np.ndarray:
    """The tool's pixels plus jaw-metal pixels within reach of the base, connected to the base."""
    h, w = mine.shape
    R = int(np.ceil(1.25 * length_px)) + 2
    u, v = int(round(base[0])), int(round(base[1]))
    u0, u1, v0, v1 = max(u - R, 0), min(u + R + 1, w), max(v - R, 0), min(v + R + 1, h)
    out = np.zeros_like(mine)
    if u0 >= u1 or v0 >= v1:
        return out
    crop = (mine[v0:v1, u0:u1] | grey[v0:v1, u0:u1]).astype(np.uint8)
    n, labels = cv2.connectedComponents(crop, connectivity=8)
    seed = np.zeros_like(crop)
    cv2.circle(seed, (u - u0, v - v0), max(2, int(0.25 * length_px)), 1, -1)
    ids = np.unique(labels[(seed > 0) & (crop > 0)])
    out[v0:v1, u0:u1] = np.isin(labels, ids[ids > 0])
    return out


def _motion_consistent(p0: np.ndarray, p1: np.ndarray, ok: np.ndarray, n: int, tol_px: float) -> np.ndarray:
    """(M,) bool: False where a tracked point (``ok``) moved from ``p0`` to ``p1`` (M, 2) by more than
    ``tol_px`` pixels away from the median motion of its ``n`` nearest other tracked points (>= 3 needed;
    with fewer the point passes). The median ignores a minority of dragged neighbours."""
    out = np.ones(p0.shape[0], dtype=bool)
    idx = np.flatnonzero(ok)
    if idx.size < 4:
        return out
    d = p1[idx] - p0[idx]
    dist = np.linalg.norm(p0[idx, None] - p0[None, idx], axis=-1)
    np.fill_diagonal(dist, np.inf)
    nb = np.argsort(dist, axis=1, kind="stable")[:, : min(n, idx.size - 1)]
    med = np.median(d[nb], axis=1)  # (m, 2)
    out[idx] = np.linalg.norm(d - med, axis=1) <= tol_px
    return out


def _predict_affine(src: np.ndarray, dst: np.ndarray, p: np.ndarray, min_spread: float = 0.0) -> np.ndarray:
    """Map ``p`` by the motion taking ``src`` (N, 2) to ``dst`` (N, 2), pixels.

    Least-squares affine with >= 3 points spread in 2D; when the points lie nearly on a line (their
    second principal spread below ``min_spread`` times the first: queries along a thin needle), the
    affine is unconstrained across the line and extrapolates wildly, so a similarity (rotation, scale,
    translation) is fitted instead; with fewer than 2 points, their mean translation.
    """
    n = src.shape[0]
    if n >= 3:
        sv = np.linalg.svd(src - src.mean(axis=0), compute_uv=False)
        if sv[0] > 1e-9 and sv[1] >= min_spread * sv[0]:
            A = np.hstack([src, np.ones((n, 1))])
            M, _, rank, _ = np.linalg.lstsq(A, dst, rcond=None)
            if rank == 3:
                return np.array([p[0], p[1], 1.0]) @ M
    if n >= 2:
        # Similarity as complex numbers: dst - mean(dst) = z * (src - mean(src)), least squares in z.
        a = (src[:, 0] - src[:, 0].mean()) + 1j * (src[:, 1] - src[:, 1].mean())
        b = (dst[:, 0] - dst[:, 0].mean()) + 1j * (dst[:, 1] - dst[:, 1].mean())
        den = float(np.vdot(a, a).real)
        if den > 1e-9:
            z = np.vdot(a, b) / den
            q = z * ((p[0] - src[:, 0].mean()) + 1j * (p[1] - src[:, 1].mean()))
            return np.array([q.real + dst[:, 0].mean(), q.imag + dst[:, 1].mean()])
    return p + np.mean(dst - src, axis=0)


def _centroids(tool_bits: np.ndarray, n_tools: int) -> np.ndarray:
    out = np.full((n_tools, 2), np.nan)
    for i in range(n_tools):
        vs, us = np.nonzero(tool_bits & np.uint8(1 << i))
        if us.size:
            out[i] = (us.mean(), vs.mean())
    return out


def _runs(frames: list[int]) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"``."""
    out, start, last = [], frames[0], frames[0]
    for f in frames[1:] + [None]:
        if f is not None and f == last + 1:
            last = f
            continue
        out.append(f"{start}-{last}" if last > start else f"{start}")
        if f is not None:
            start = last = f
    return ", ".join(out)


# ---------------------------------------------------------------------------------------------- plugins


@dataclass(frozen=True, kw_only=True)
class TracksCotrackerConfig(StageConfig):
    """CoTracker3 offline predictor (``cotracker`` package and a local checkpoint, no download)."""

    checkpoint: str = ""
    """Path of the CoTracker3 checkpoint (``scaled_offline.pth``)."""
    device: str = "cuda"
    """Torch device."""
    tool_margin_px: int = 2
    """A query within this many pixels of a tool mask counts as occluded, pixels."""

    def __post_init__(self) -> None:
        if self.tool_margin_px < 0:
            raise ConfigError(f"TracksCotrackerConfig.tool_margin_px must be >= 0, got {self.tool_margin_px!r}")


@register_stage
class TracksCotracker(FrameStage):
    """``tracks2d: cotracker``: all points tracked jointly by CoTracker3; same outputs as ``lk``."""

    name = "tracks2d"
    impl = "cotracker"
    version = "1"
    config_cls = TracksCotrackerConfig
    inputs = ("frames", "masks", "queries", "prompts")
    outputs = ("tracks_uv", "visible", "tool_kp_uv", "tool_kp_visible")
    causal = False  # needs the whole clip before its first output: offline only (flowkit.etl.online)

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Refuses with :class:`PluginUnavailableError` unless ``cotracker`` and the checkpoint exist."""
        try:
            import cotracker  # noqa: F401
        except ImportError:
            raise PluginUnavailableError(
                "tracks2d: cotracker needs the 'cotracker' package (pip install "
                "'git+https://github.com/facebookresearch/co-tracker'), which is not installed; use tracks2d: lk"
            ) from None
        if not self.config.checkpoint or not Path(self.config.checkpoint).is_file():
            raise PluginUnavailableError(
                f"tracks2d: cotracker checkpoint {self.config.checkpoint!r} not found (tracks2d.checkpoint); "
                "download a CoTracker3 checkpoint and set tracks2d.checkpoint, or use tracks2d: lk"
            )
        prompts = rectified_prompts(ctx, self.name)
        return self._run(ctx, inputs, frames, prompts)

    def _run(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays], prompts: Any) -> Iterator[Arrays]:  # pragma: no cover
        import torch
        from cotracker.predictor import CoTrackerPredictor

        cfg = self.config
        items = list(frames)  # the offline predictor needs the whole clip
        video = torch.from_numpy(np.stack([np.asarray(i["left"]) for i in items])).permute(0, 3, 1, 2)[None].float()
        queries = np.asarray(inputs["queries"]["queries_uv"], dtype=np.float32).reshape(-1, 2)
        kp0 = np.stack([t.keypoints() for t in prompts.tools]).reshape(-1, 2) if prompts.tools else np.zeros((0, 2))
        pts = np.concatenate([queries, kp0.astype(np.float32)])
        # queries: (B, N, 3) as (t, x, y)
        qt = torch.from_numpy(np.concatenate([np.zeros((len(pts), 1), np.float32), pts], axis=1))[None]
        model = CoTrackerPredictor(checkpoint=cfg.checkpoint).to(cfg.device)
        with torch.inference_mode():
            tracks, vis = model(video.to(cfg.device), queries=qt.to(cfg.device))  # (1, T, N, 2), (1, T, N)
        tracks = tracks[0].cpu().numpy()
        vis = vis[0].cpu().numpy() > 0.5
        k = len(queries)
        n_tools = len(prompts.tools)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.tool_margin_px + 1,) * 2)
        for t, item in enumerate(items):
            near = cv2.dilate((frame_array(item, inputs, "masks", "tool_mask", t) > 0).astype(np.uint8), kernel) > 0
            qv = vis[t, :k] & ~_in_mask(near, tracks[t, :k].astype(np.float64))
            quv = np.where(qv[:, None], tracks[t, :k], np.nan).astype(np.float32)
            kv = vis[t, k:]
            kuv = np.where(kv[:, None], tracks[t, k:], np.nan).astype(np.float32)
            yield {
                "tracks_uv": quv,
                "visible": qv,
                "tool_kp_uv": kuv.reshape(n_tools, 3, 2),
                "tool_kp_visible": kv.reshape(n_tools, 3),
            }


@dataclass(frozen=True, kw_only=True)
class TracksLitetrackerConfig(StageConfig):
    """LiteTracker (the tracker the paper uses); a local checkpoint is required."""

    checkpoint: str = ""
    """Path of the LiteTracker checkpoint."""
    device: str = "cuda"
    """Torch device."""


@register_stage
class TracksLitetracker(FrameStage):
    """``tracks2d: litetracker``: reserved; refuses until the package and its API are integrated."""

    name = "tracks2d"
    impl = "litetracker"
    version = "0"
    config_cls = TracksLitetrackerConfig
    inputs = ("frames", "masks", "queries", "prompts")
    outputs = ("tracks_uv", "visible", "tool_kp_uv", "tool_kp_visible")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Always refuses with :class:`PluginUnavailableError` (not integrated yet)."""
        try:
            import litetracker  # noqa: F401
        except ImportError:
            raise PluginUnavailableError(
                "tracks2d: litetracker needs the 'litetracker' package, which is not installed; "
                "use tracks2d: lk or tracks2d: cotracker"
            ) from None
        raise PluginUnavailableError(
            "tracks2d: litetracker is installed but flowkit does not integrate its API yet; "
            "use tracks2d: lk or tracks2d: cotracker"
        )
