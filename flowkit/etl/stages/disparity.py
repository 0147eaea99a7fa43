"""Stage ``disparity: sgbm``: OpenCV semi-global block matching on the rectified pair.

Output per frame, in the left rectified image: ``disparity_px`` (H, W) float32, sub-pixel (SGBM's 1/16 px
fixed point), NaN where invalid; ``valid`` (H, W) bool. Validity combines SGBM's uniqueness test, its
internal left-right consistency check (``disp12MaxDiff``), speckle filtering (``speckleWindowSize`` /
``speckleRange``), and optionally an explicit left-right check against a right-view disparity map.

When the pipeline has a ``masks`` stage, matching is restricted to where later stages read depth, the
main speed lever; pixels outside are invalid (NaN). With ``roi_mode: components`` (default) that is one
box per mask component: the object mask's bounding box and each tool's, each grown by ``roi_margin_px``
(boxes whose union costs no more than the two apart are merged), so an idle tool at the image edge does
not stretch the region over the whole width; ``roi_mode: box`` uses the masks stage's single ``roi``
(bounding box of object and tools) grown by ``roi_margin_px``. Each box is matched on a crop widened to
the left by the search range. Learned-stereo plugins (e.g. FoundationStereo) register as other ``disparity`` impls
with the same outputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from flowkit.errors import ConfigError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclass(frozen=True, kw_only=True)
class SGBMConfig(StageConfig):
    min_disparity: int | None = None
    """Smallest disparity searched, pixels; None: from the far end of ``working_distance_mm`` and the
    calibration (0 when ``num_disparities`` is given alone, as before)."""
    num_disparities: int | None = None
    """Search range, pixels; a positive multiple of 16. None (default): derived from the calibration and
    ``working_distance_mm`` (:func:`disparity_range_px`), so a close-range endoscope is not cut off."""
    working_distance_mm: tuple[float, float] = (30.0, 200.0)
    """Nearest and farthest depth the search must cover, millimetres (rectified left camera). The default
    spans the working distances of surgical stereo endoscopes (dVRK tissue at 40-80 mm, laparoscopes to
    ~150 mm); with fx = 1228 px and a 4.1 mm baseline it searches 24-183 px."""
    edge_warn_fraction: float = 0.01
    """Warn when more than this fraction of an episode's valid pixels sit within 1 px of either end of the
    search range (the scene is nearer or farther than the range covers), or of frame 0's sparse feature
    matches lie beyond its largest disparity."""
    range_check: bool = True
    """Check the search range against sparse feature matches (SIFT, same-row) on frame 0: SGBM mostly
    invalidates pixels beyond its range instead of placing them at the edge, so the edge count alone can
    miss a range that is far too short."""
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
    """Margin added around the region of interest (each box), pixels."""
    roi_mode: str = "components"
    """``components``: one box per object/tool mask (merged where they overlap); ``box``: the masks
    stage's single ``roi``."""

    def __post_init__(self) -> None:
        if self.num_disparities is not None and (self.num_disparities <= 0 or self.num_disparities % 16):
            raise ConfigError(f"disparity.num_disparities must be a positive multiple of 16 or null (derived from "
                              f"the calibration), got {self.num_disparities}")
        if self.min_disparity is not None and self.min_disparity < 0:
            raise ConfigError(f"disparity.min_disparity must be >= 0 or null, got {self.min_disparity}")
        near, far = (float(v) for v in self.working_distance_mm)
        if not 0 < near < far:
            raise ConfigError(f"disparity.working_distance_mm must be [near, far] with 0 < near < far (millimetres), "
                              f"got {list(self.working_distance_mm)}; e.g. --set disparity.working_distance_mm=[30,200]")
        if not 0 <= self.edge_warn_fraction <= 1:
            raise ConfigError(f"disparity.edge_warn_fraction must be in [0, 1], got {self.edge_warn_fraction}")
        if self.block_size < 1 or self.block_size % 2 == 0 or self.block_size > 11:
            raise ConfigError(f"disparity.block_size must be odd and in 1..11, got {self.block_size}")
        if self.mode not in _MODES:
            raise ConfigError(f"disparity.mode must be one of {sorted(_MODES)}, got {self.mode!r}")
        if self.p1 is not None and self.p2 is not None and self.p2 <= self.p1:
            raise ConfigError(f"disparity.p2 ({self.p2}) must exceed disparity.p1 ({self.p1})")
        if self.uniqueness_ratio < 0 or self.speckle_window_size < 0 or self.speckle_range < 0:
            raise ConfigError("disparity.uniqueness_ratio, speckle_window_size and speckle_range must be >= 0")
        if self.roi_mode not in ("components", "box"):
            raise ConfigError(f"disparity.roi_mode must be 'components' or 'box', got {self.roi_mode!r}")
        if self.roi_margin_px < 0:
            raise ConfigError(f"disparity.roi_margin_px must be >= 0, got {self.roi_margin_px}")
        if self.lr_check_px is not None and self.lr_check_px <= 0:
            raise ConfigError(f"disparity.lr_check_px must be positive or null, got {self.lr_check_px}")

    def resolved(self, fx_px: float, baseline_m: float) -> SGBMConfig:
        """This config with ``min_disparity`` / ``num_disparities`` filled in for a rectified rig.

        Explicit values are kept; ``num_disparities`` alone keeps the old ``min_disparity = 0``; otherwise the
        range comes from :func:`disparity_range_px` over ``working_distance_mm``.
        """
        if self.num_disparities is not None:
            return self if self.min_disparity is not None else self.replace(min_disparity=0)
        lo, num = disparity_range_px(fx_px, baseline_m, self.working_distance_mm)
        if self.min_disparity is not None:
            hi = lo + num
            lo = self.min_disparity
            num = max(16, 16 * math.ceil((hi - lo) / 16))
        return self.replace(min_disparity=lo, num_disparities=num)


def disparity_range_px(fx_px: float, baseline_m: float, working_distance_mm: tuple[float, float]) -> tuple[int, int]:
    """``(min_disparity, num_disparities)`` that cover depths ``[near, far]`` mm on a rectified rig.

    ``d = fx * B / Z`` (pixels, with ``fx`` in pixels and ``B`` the baseline): the far end gives the smallest
    disparity, the near end the largest; one pixel of margin is added at each end so that a surface at the
    working distance's limit does not sit at the edge of the search, and the span is rounded up to SGBM's
    multiple of 16. Example: fx = 1228 px, B = 4.1 mm, 30-200 mm -> d in [25.2, 167.8] -> (24, 160).
    """
    if not (np.isfinite(fx_px) and fx_px > 0 and np.isfinite(baseline_m) and baseline_m > 0):
        raise ConfigError(f"disparity range: need a positive focal length and baseline, got fx = {fx_px} px, "
                          f"baseline = {baseline_m} m; check the calibration's K and T")
    near_mm, far_mm = (float(v) for v in working_distance_mm)
    fb_px_mm = float(fx_px) * float(baseline_m) * 1000.0
    lo = max(0, math.floor(fb_px_mm / far_mm) - 1)
    hi = math.ceil(fb_px_mm / near_mm) + 1
    return lo, max(16, 16 * math.ceil((hi - lo) / 16))


def _with_range(cfg: SGBMConfig) -> SGBMConfig:
    """``cfg`` with an explicit search range (``min_disparity`` 0 when only ``num_disparities`` is given)."""
    if cfg.num_disparities is None:
        raise ConfigError("disparity: the search range is not set; give num_disparities (and min_disparity), "
                          "or resolve it for a rig with cfg.resolved(fx_px, baseline_m)")
    return cfg if cfg.min_disparity is not None else cfg.replace(min_disparity=0)


def make_sgbm(cfg: SGBMConfig) -> cv2.StereoSGBM:
    """The configured OpenCV matcher."""
    cfg = _with_range(cfg)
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


RightCrop = Callable[[int, int, int, int], np.ndarray]
"""``(x0, y0, x1, y1) -> `` rows ``y0:y1``, columns ``x0:x1`` of the rectified right image."""


def compute_disparity(left: np.ndarray, right: np.ndarray | RightCrop, cfg: SGBMConfig, *,
                      matcher: cv2.StereoSGBM | None = None,
                      roi: tuple[int, int, int, int] | None = None,
                      rois: list[tuple[int, int, int, int]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Disparity of a rectified pair.

    Args:
        left: (H, W, 3) uint8 RGB or (H, W) uint8, rectified.
        right: the same for the right image, or a function returning a crop of it (``RightCrop``), so
            that a caller holding the raw image rectifies only the crops that are matched.
        roi: optional (x0, y0, x1, y1) pixel box in the left image; matching runs on that box (widened
            to the left by the search range) and everything outside it is invalid.
        rois: optional list of such boxes, each matched on its own crop (``roi`` is then ignored);
            where boxes overlap the first one's disparities are kept.

    Returns:
        disparity_px: (H, W) float32, pixels, NaN where invalid; valid: (H, W) bool.
    """
    cfg = _with_range(cfg)
    matcher = matcher if matcher is not None else make_sgbm(cfg)
    if isinstance(right, np.ndarray):
        right = _cropper(right)
    h, w = left.shape[:2]
    out = np.full((h, w), np.nan, np.float32)
    for box in rois if rois is not None else [roi if roi is not None else (0, 0, w, h)]:
        _match_box(left, right, cfg, matcher, box, out)
    return out, np.isfinite(out)


def _cropper(image: np.ndarray) -> RightCrop:
    """The ``RightCrop`` of an image held whole."""

    def crop(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        return image[y0:y1, x0:x1]

    return crop


def _grey(img: np.ndarray, cfg: SGBMConfig) -> np.ndarray:
    """The crop SGBM matches: grey (``cvtColor`` is per pixel, so grey of a crop = crop of the grey)."""
    if not cfg.color and img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def _match_box(left: np.ndarray, right: RightCrop, cfg: SGBMConfig, matcher: cv2.StereoSGBM,
               box: tuple[int, int, int, int], out: np.ndarray) -> None:
    """Match the (x0, y0, x1, y1) box of a rectified pair and write its disparities into ``out``."""
    h, w = left.shape[:2]
    x0, y0, x1, y1 = (int(v) for v in box)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
    if x1 <= x0 or y1 <= y0:
        return
    # Matching needs the search range (and the block) to the left of the box.
    pad = cfg.num_disparities + cfg.min_disparity + cfg.block_size
    cx0 = max(0, x0 - pad)
    cy0, cy1 = max(0, y0 - cfg.block_size), min(h, y1 + cfg.block_size)
    # SGBM needs a crop wider than its search range and block: a box at the left border narrower than that made
    # OpenCV allocate a negative size (needle_pickup seed 35 at 320x240); widen such a crop to the right (only
    # the box is kept), or leave the box unmatched when the image itself is too narrow.
    cx1 = max(x1, min(w, cx0 + cfg.num_disparities + cfg.block_size + 1))
    if cx1 - cx0 <= cfg.num_disparities + cfg.block_size:
        return
    l_crop = _grey(left[cy0:cy1, cx0:cx1], cfg)
    r_crop = _grey(right(cx0, cy0, cx1, cy1), cfg)
    raw = matcher.compute(l_crop, r_crop)  # int16, 1/16 px
    if cfg.lr_check_px is None:
        # Only the box (not the left padding, whose leftmost columns SGBM cannot match) is kept.
        raw = raw[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0]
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
        disp, valid = disp[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0], valid[y0 - cy0:y1 - cy0, x0 - cx0:x1 - cx0]
    disp[~valid] = np.nan
    # Where boxes overlap, the first one matched keeps its pixels.
    dst = out[y0:y1, x0:x1]
    np.copyto(dst, disp, where=np.isnan(dst))


def component_boxes(object_mask: np.ndarray, tool_mask: np.ndarray, margin: int,
                    pad_left: int = 0) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1), exclusive ends, of the object mask and of each tool bit, grown by ``margin``.

    Two boxes are merged when matching their union (each widened by ``pad_left`` columns, the search
    range SGBM needs to their left) costs no more pixels than matching both.
    """
    h, w = object_mask.shape
    masks = [np.asarray(object_mask) > 0]
    bits = np.asarray(tool_mask)
    masks += [(bits & np.uint8(1 << i)) > 0 for i in range(8) if np.any(bits & np.uint8(1 << i))]
    boxes = []
    for m in masks:
        pts = cv2.findNonZero(m.astype(np.uint8))
        if pts is None:
            continue
        x, y, bw, bh = cv2.boundingRect(pts)
        boxes.append((max(x - margin, 0), max(y - margin, 0), min(x + bw + margin, w), min(y + bh + margin, h)))

    def cost(b):
        return (b[2] - max(b[0] - pad_left, 0)) * (b[3] - b[1])

    merged = True
    while merged and len(boxes) > 1:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                u = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                if cost(u) <= cost(a) + cost(b):
                    boxes[i] = u
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return boxes


@register_stage
class SGBMDisparityStage(FrameStage):
    """OpenCV StereoSGBM with left-right check, speckle filtering and sub-pixel output."""

    name = "disparity"
    impl = "sgbm"
    version = "3"
    config_cls = SGBMConfig
    inputs = ("frames",)
    optional_inputs = ("masks",)
    outputs = ("disparity_px", "valid")

    def process_frames(self, ctx, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        cfg = self.config.resolved(*_rig(ctx))
        self._range = (cfg.min_disparity, cfg.num_disparities)
        self._counts = np.zeros(3, np.int64)  # valid, at the near edge, at the far edge
        self._sparse: np.ndarray | None = None  # frame 0's same-row feature-match disparities, pixels
        matcher = make_sgbm(cfg)
        pad = cfg.num_disparities + cfg.min_disparity + cfg.block_size
        for frame in frames:
            roi, rois = None, None
            if cfg.use_roi and cfg.roi_mode == "components" and "masks.object_mask" in frame:
                tools = frame.get("masks.tool_mask", np.zeros_like(frame["masks.object_mask"]))
                rois = component_boxes(frame["masks.object_mask"], tools, cfg.roi_margin_px, pad) or None
            elif cfg.use_roi and "masks.roi" in frame:
                x0, y0, x1, y1 = (int(v) for v in frame["masks.roi"])
                m = cfg.roi_margin_px
                roi = (x0 - m, y0 - m, x1 + m, y1 + m)
            # The runner's frame item rectifies only the crops that are matched (right_region).
            right = getattr(frame, "right_region", None) or frame["right"]
            if cfg.range_check and self._sparse is None:
                from flowkit.calib.check import row_aligned_disparities

                self._sparse = row_aligned_disparities(frame["left"], frame["right"])
            disp, valid = compute_disparity(frame["left"], right, cfg, matcher=matcher, roi=roi, rois=rois)
            self._counts += edge_counts(disp, cfg.min_disparity, cfg.num_disparities)
            yield {"disparity_px": disp, "valid": valid}

    def finalize(self, ctx) -> tuple[Arrays, StageOutput]:
        """The search range used and how much of the episode sat at its edges (a warning above the limit)."""
        lo, num = getattr(self, "_range", (self.config.min_disparity, self.config.num_disparities))
        n_valid, n_near, n_far = (int(v) for v in getattr(self, "_counts", np.zeros(3, np.int64)))
        near_frac = n_near / n_valid if n_valid else 0.0
        far_frac = n_far / n_valid if n_valid else 0.0
        meta = {"min_disparity_px": lo, "num_disparities": num, "valid_pixels": n_valid,
                "near_edge_fraction": near_frac, "far_edge_fraction": far_frac}
        warnings = []
        fx_px, baseline_m = _rig(ctx)
        fb_px_mm = fx_px * baseline_m * 1000.0
        limit = self.config.edge_warn_fraction
        hi = lo + num - 1

        def depth_mm(d: float) -> str:
            return f"{fb_px_mm / d:.0f} mm" if d > 0 else "infinity"

        sparse = getattr(self, "_sparse", None)
        sparse_ok = sparse is not None and sparse.size >= 12
        beyond_near = beyond_far = 0.0
        if sparse_ok:
            beyond_near, beyond_far = float(np.mean(sparse > hi)), float(np.mean(sparse < lo))
            meta.update(sparse_matches=int(sparse.size), sparse_disparity_px_p1=float(np.percentile(sparse, 1)),
                        sparse_disparity_px_p99=float(np.percentile(sparse, 99)),
                        sparse_beyond_fraction=beyond_near, sparse_below_fraction=beyond_far)
        # SGBM mostly invalidates what lies beyond its range, so frame 0's feature matches are the stronger
        # evidence; the edge counts are the evidence on every frame (and the only one without matches). At the
        # far end the edge count alone also fires when SGBM mismatches a scene that is too near, so where
        # matches exist they must confirm it.
        too_near = near_frac > limit or beyond_near > limit
        too_far = lo > 0 and (beyond_far > limit if sparse_ok else far_frac > limit)
        hi_needed = max(hi, 1.25 * meta["sparse_disparity_px_p99"]) if sparse_ok and beyond_near > limit else 2.0 * hi
        lo_needed = 0.8 * meta["sparse_disparity_px_p1"] if sparse_ok and beyond_far > limit else lo / 2.0
        hint = self._range_hint(lo, hi, lo_needed if too_far else lo, hi_needed if too_near else hi, fb_px_mm)
        if too_near:
            evidence = [f"{100 * near_frac:.1f} % of valid pixels sit at that edge"]
            if sparse_ok:
                evidence.append(f"{100 * beyond_near:.1f} % of frame 0's {sparse.size} feature matches lie beyond it, "
                                f"up to {meta['sparse_disparity_px_p99']:.0f} px "
                                f"({depth_mm(meta['sparse_disparity_px_p99'])})")
            warnings.append(f"the scene is nearer than the disparity search covers (largest disparity {hi} px = "
                            f"{depth_mm(hi)}): {'; '.join(evidence)}; SGBM leaves it invalid or wrong there; {hint}")
        if too_far:
            evidence = [f"{100 * far_frac:.1f} % of valid pixels sit at that edge"]
            if sparse_ok:
                evidence.append(f"{100 * beyond_far:.1f} % of frame 0's {sparse.size} feature matches lie below it, "
                                f"down to {meta['sparse_disparity_px_p1']:.0f} px "
                                f"({depth_mm(meta['sparse_disparity_px_p1'])})")
            warnings.append(f"the scene is farther than the disparity search covers (smallest disparity {lo} px = "
                            f"{depth_mm(lo)}): {'; '.join(evidence)}; {hint}")
        return {}, StageOutput(meta=meta, warnings=warnings)

    def _range_hint(self, lo: int, hi: int, lo_needed: float, hi_needed: float, fb_px_mm: float) -> str:
        """How to widen the search to ``[lo_needed, hi_needed]`` disparities (pixels)."""
        cfg = self.config
        if cfg.num_disparities is not None:
            new_lo = max(0, math.floor(lo_needed))
            sets = [f"disparity.min_disparity={new_lo}"] if new_lo != lo else []
            sets.append(f"disparity.num_disparities={16 * math.ceil((max(hi_needed, hi) + 1 - new_lo) / 16)}")
            return (f"widen it: {' '.join('--set ' + x for x in sets)}, or drop num_disparities to derive the range "
                    "from the calibration and disparity.working_distance_mm")
        near_mm, far_mm = (float(v) for v in cfg.working_distance_mm)
        if hi_needed > hi:
            near_mm = max(1, math.floor(fb_px_mm / hi_needed))
        if lo_needed < lo:
            far_mm = math.ceil(fb_px_mm / lo_needed) if lo_needed > 0 else 100 * far_mm
        return f"widen it: --set disparity.working_distance_mm=[{near_mm:g},{far_mm:g}]"


def _rig(ctx) -> tuple[float, float]:
    """(fx of the rectified left camera in pixels, baseline in metres); NaN without a context."""
    if ctx is None:
        return math.nan, math.nan
    return float(ctx.rect.K_rect[0, 0]), float(ctx.rect.baseline_m)


def edge_counts(disparity_px: np.ndarray, min_disparity: int, num_disparities: int) -> np.ndarray:
    """``[valid, near, far]`` pixel counts: valid disparities, those within 1 px of the largest disparity
    searched (``min + num - 1``: nearer than the range) and within 1 px of the smallest (``min``: farther)."""
    d = disparity_px[np.isfinite(disparity_px)]
    hi = min_disparity + num_disparities - 1
    return np.array([d.size, np.count_nonzero(d >= hi - 1), np.count_nonzero(d <= min_disparity + 1)], np.int64)
