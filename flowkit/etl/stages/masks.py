"""``masks``: per-frame object and tool masks from frame-0 prompts (paper Sec. III-B, segmentation).

Implementations:

- ``masks: classical`` (default, CPU, no weights): frame 0 is segmented from the prompts (tools by a
  grey/metallic colour model grown from their jaw prompts, the object by GrabCut seeded by its box and
  clicks with the tools as background, on the box plus a margin), then each frame's masks are warped into
  the next frame with dense optical flow (DIS, computed only on a window around the previous masks) and
  refined there: the object by a foreground/background colour histogram learned at frame 0 and updated
  as it goes (or, with ``refine: grabcut``, GrabCut) in a band around the warped mask, each tool by its
  colour model around its warped mask. See ``docs/extraction.md``.
- ``masks: sam2``: SAM 2's video predictor from a local checkpoint (:mod:`flowkit.etl.stages.masks_sam2`).

Outputs per frame ``t`` (stacked by the runner into ``(T, ...)``):

- ``object_mask``: (T, H, W) uint8, 1 on visible object pixels, 0 elsewhere; left rectified image.
- ``tool_mask``: (T, H, W) uint8 bit field, bit ``i`` set on pixels of tool ``i`` (prompt order).
- ``roi``: (T, 4) int32 ``(u0, v0, u1, v1)`` pixels, ``u1``/``v1`` exclusive: bounding box of object and
  tools dilated by ``roi_margin_px`` and clipped to the image (the whole image when both are empty); the
  region of interest of the ``disparity`` stage.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, InputError, StageError
from flowkit.etl.prompts import Prompts
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput

MAX_TOOLS = 8  # tool_mask is a uint8 bit field
_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def rectified_prompts_and_warnings(ctx: Any, stage: str) -> tuple[Prompts, list[str]]:
    """:func:`rectified_prompts` and the messages of the :class:`~flowkit.etl.prompts.PromptWarning` it raised
    (a box clipped at the image border), for the stage's warnings: they reach the manifest and the user
    instead of only Python's warning filter."""
    import warnings

    from flowkit.etl.prompts import PromptWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PromptWarning)
        prompts = rectified_prompts(ctx, stage)
    messages = []
    for w in caught:
        if issubclass(w.category, PromptWarning):
            if str(w.message) not in messages:
                messages.append(str(w.message))
        else:  # not ours: hand it on
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return prompts, messages


def rectified_prompts(ctx: Any, stage: str) -> Prompts:
    """``ctx.prompts`` checked against the image and mapped into rectified left-image pixels.

    Raises :class:`InputError` naming the episode when the episode has no prompts or a prompt lies
    outside the raw or rectified image (a box that crosses the border is clipped with a
    :class:`~flowkit.etl.prompts.PromptWarning`).
    """
    prompts = ctx.prompts
    if prompts is None:
        raise InputError(
            f"episode {ctx.episode}: stage {stage} needs frame-0 prompts but the episode has none; "
            "write prompts.json next to the recording (see flowkit.etl.prompts)"
        )
    width, height = ctx.image_size
    prompts.check_inside(width, height)
    rect = prompts.to_rectified(ctx.calibration, ctx.rect)
    if rect is not prompts:
        try:
            rect.check_inside(width, height)
        except InputError as exc:
            raise InputError(
                f"{exc} (after rectification: the prompt falls in the part of the raw image that "
                "rectification crops away; move it inwards)"
            ) from None
    return rect


def _check_nonneg(cfg: Any, *names: str) -> None:
    for n in names:
        v = getattr(cfg, n)
        if v < 0:
            raise ConfigError(f"{type(cfg).__name__}.{n} must be >= 0, got {v!r}")


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _disk(r)) > 0 if r > 0 else mask.astype(bool)


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), _disk(r)) > 0 if r > 0 else mask.astype(bool)


def _components_touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Union of the 8-connected components of ``mask`` that contain at least one ``seeds`` pixel."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, dtype=bool)
    keep = np.zeros(n, dtype=bool)  # a lookup table over labels: cheaper than np.isin
    keep[labels[seeds & mask]] = True
    keep[0] = False
    return np.take(keep, labels)


def _bbox(mask: np.ndarray, margin: int, shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """(u0, v0, u1, v1), exclusive ends, of ``mask`` dilated by ``margin`` and clipped; None if empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = shape
    return (
        max(int(cols[0]) - margin, 0),
        max(int(rows[0]) - margin, 0),
        min(int(cols[-1]) + 1 + margin, w),
        min(int(rows[-1]) + 1 + margin, h),
    )


def _points_mask(shape: tuple[int, int], uv: np.ndarray, radius: int) -> np.ndarray:
    m = np.zeros(shape, dtype=np.uint8)
    for u, v in np.asarray(uv).reshape(-1, 2):
        cv2.circle(m, (round(u), round(v)), int(radius), 1, -1)
    return m > 0


@dataclass(frozen=True, kw_only=True)
class MasksClassicalConfig(StageConfig):
    """Prompt-driven classical segmentation and flow propagation. Lengths in pixels of the rectified image."""

    grabcut_iters: int = 4
    """GrabCut iterations (frame 0, and every refinement with ``refine: grabcut``)."""
    grabcut_margin_px: int = 48
    """Frame-0 GrabCut runs on the object box (or its colour-grown start region) plus this margin, which
    is also where its background model is learned; pixels farther out are background."""
    seed_radius_px: int = 3
    """Radius of the disk around each object click (and each jaw keypoint) taken as sure foreground."""
    object_color_tol: float = 30.0
    """Without a box: pixels within this CIELAB distance of the clicks' mean colour, connected to a click,
    form GrabCut's probable-foreground start region."""
    tool_max_saturation: int = 80
    """Tools are grey/metallic: a tool pixel has HSV saturation <= this (0..255)."""
    tool_color_tol: float = 35.0
    """A tool pixel lies within this CIELAB distance of the mean colour under the tool's jaw prompts."""
    band_px: int = 4
    """Half-width of the band around a warped tool mask (and, with ``refine: grabcut``, object mask) that
    refinement may relabel, pixels."""
    color_band_px: int = 2
    """``refine: color``: half-width of the band around the warped object mask that the colour model may
    relabel, pixels (DIS flow is accurate to a pixel or two; a wider band lets colour errors grow)."""
    refine: str = "color"
    """Per-frame object refinement in the band: ``color`` (foreground/background RGB histograms, cheap)
    or ``grabcut`` (GrabCut in the band every frame: ~6x slower stage on single_reveal, IoU 0.925 vs 0.958)."""
    color_prior: float = 1.0
    """``refine: color``: log-likelihood-ratio bonus (nats) for keeping a band pixel's warped label; colours
    the histograms cannot tell apart keep the label the flow gives them."""
    color_update: float = 0.2
    """``refine: color``: rate at which each frame's refined masks update the histograms (0 keeps the
    frame-0 model)."""
    flow: str = "dis"
    """Dense optical flow used to warp masks to the next frame: ``dis`` (OpenCV DIS) or ``farneback``."""
    dis_preset: str = "ultrafast"
    """DIS preset: ``ultrafast``, ``fast`` or ``medium``."""
    window_margin_px: int = 32
    """Flow and refinement run on the previous frame's object and tool boxes plus this margin (the
    largest motion per frame they follow); -1 uses the whole image."""
    roi_margin_px: int = 16
    """Margin added around object and tools for ``roi``, pixels."""
    min_object_px: int = 16
    """Frame-0 object masks smaller than this many pixels count as empty (StageError)."""

    def __post_init__(self) -> None:
        _check_nonneg(self, "seed_radius_px", "band_px", "color_band_px", "roi_margin_px", "min_object_px", "grabcut_margin_px",
                      "color_prior")
        if self.grabcut_iters < 1:
            raise ConfigError(f"MasksClassicalConfig.grabcut_iters must be >= 1, got {self.grabcut_iters!r}")
        if not 0 <= self.tool_max_saturation <= 255:
            raise ConfigError(
                f"MasksClassicalConfig.tool_max_saturation must be in [0, 255], got {self.tool_max_saturation!r}"
            )
        for n in ("object_color_tol", "tool_color_tol"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"MasksClassicalConfig.{n} must be > 0, got {getattr(self, n)!r}")
        if self.flow not in ("farneback", "dis"):
            raise ConfigError(f"MasksClassicalConfig.flow must be 'farneback' or 'dis', got {self.flow!r}")
        if self.dis_preset not in _DIS_PRESETS:
            raise ConfigError(
                f"MasksClassicalConfig.dis_preset must be one of {sorted(_DIS_PRESETS)}, got {self.dis_preset!r}"
            )
        if self.refine not in ("color", "grabcut"):
            raise ConfigError(f"MasksClassicalConfig.refine must be 'color' or 'grabcut', got {self.refine!r}")
        if not 0.0 <= self.color_update <= 1.0:
            raise ConfigError(f"MasksClassicalConfig.color_update must be in [0, 1], got {self.color_update!r}")
        if self.window_margin_px < -1:
            raise ConfigError(
                f"MasksClassicalConfig.window_margin_px must be >= 0 or -1 (whole image), got {self.window_margin_px!r}"
            )


class _ToolModel:
    """Colour model of one tool: mean CIELAB colour of its grey pixels under the jaw prompts."""

    def __init__(self, mean_lab: np.ndarray):
        self.mean_lab = mean_lab

    def candidates(self, lab: np.ndarray, grey: np.ndarray, tol: float) -> np.ndarray:
        return grey & (np.linalg.norm(lab - self.mean_lab, axis=-1) <= tol)


class _ColorModel:
    """Object and background RGB histograms (16 levels per channel) for the band refinement.

    The background histogram is learned from a ring around the object (and the tools), the pixels a band
    refinement has to tell apart from it; normalised densities, so a thin object (a needle) keeps its
    edge colours against the much larger background.
    """

    BINS = 16 ** 3

    def __init__(self, fg: np.ndarray, bg: np.ndarray):
        self.fg = fg / max(fg.sum(), 1.0)
        self.bg = bg / max(bg.sum(), 1.0)
        self._table()

    @staticmethod
    def index(rgb: np.ndarray) -> np.ndarray:
        """(H, W) uint16 histogram bin (0..4095) of every pixel of an (H, W, 3) uint8 image."""
        q = rgb >> 4
        idx = q[..., 0].astype(np.uint16)  # 12 bits: uint16 halves the memory traffic of int32
        idx <<= 4
        idx |= q[..., 1]
        idx <<= 4
        idx |= q[..., 2]
        return idx

    @staticmethod
    def regions(obj: np.ndarray, tools_any: np.ndarray, band_px: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels that train the model: the object's interior, and a ring outside it (tools included)."""
        fg = _erode(obj, 1)
        fg = fg if fg.any() else obj
        ring = max(3 * band_px, 6)
        bg = (_dilate(obj, ring) & ~_dilate(obj, 1)) | tools_any
        return fg, bg

    @classmethod
    def from_frame(cls, rgb: np.ndarray, obj: np.ndarray, tools_any: np.ndarray, band_px: int) -> _ColorModel:
        idx = cls.index(rgb)
        fg, bg = cls.regions(obj, tools_any, band_px)
        return cls(np.bincount(idx[fg], minlength=cls.BINS).astype(np.float64),
                   np.bincount(idx[bg], minlength=cls.BINS).astype(np.float64))

    def update(self, idx: np.ndarray, obj: np.ndarray, tools_any: np.ndarray, band_px: int, rate: float) -> None:
        """Move the histograms towards those of ``obj`` (and its ring) in this window by ``rate``."""
        for name, sel in zip(("fg", "bg"), self.regions(obj, tools_any, band_px)):
            if sel.any():
                h = np.bincount(idx[sel], minlength=self.BINS).astype(np.float64)
                setattr(self, name, (1 - rate) * getattr(self, name) + rate * h / h.sum())
        self._table()

    def _table(self) -> None:
        eps = 1e-4  # colours neither histogram has seen get a log ratio of ~0: the warped label decides
        self.table = np.log((self.fg + eps) / (self.bg + eps)).astype(np.float32)

    def llr(self, idx: np.ndarray) -> np.ndarray:
        """log p(colour | object) - log p(colour | background) per pixel."""
        return np.take(self.table, idx)


@dataclass
class _MaskState:
    """The masks carried from one frame to the next (full-image bool), empty outside ``where``."""

    obj_full: np.ndarray
    """Object including the parts hidden under tools: what is warped to the next frame."""
    tools: list[np.ndarray]
    """One mask per tool, prompt order."""
    where: tuple[int, int, int, int]
    """(u0, v0, u1, v1): every mask is empty outside this box."""


@register_stage
class MasksClassical(FrameStage):
    """``masks: classical``: GrabCut + colour models at frame 0, optical-flow propagation after."""

    name = "masks"
    impl = "classical"
    version = "3"  # 3: GrabCut RNG reset per episode (masks no longer depend on earlier episodes)
    config_cls = MasksClassicalConfig
    inputs = ("frames", "prompts")
    outputs = ("object_mask", "tool_mask", "roi")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Yield ``object_mask`` (H, W) uint8, ``tool_mask`` (H, W) uint8 bits, ``roi`` (4,) int32 per frame."""
        prompts, prompt_warnings = rectified_prompts_and_warnings(ctx, self.name)  # raise before frame 0 is read
        self._warnings: list[str] = list(prompt_warnings)
        self._empty_from: int | None = None
        return self._run(ctx, prompts, frames)

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Warnings (object lost) gathered while streaming."""
        warnings = list(getattr(self, "_warnings", []))
        if getattr(self, "_empty_from", None) is not None:
            warnings.append(
                f"episode {ctx.episode}: the object mask is empty from frame {self._empty_from} on "
                "(object left the view or the propagation lost it); check the prompts or use masks: sam2"
            )
        return {}, StageOutput(warnings=warnings)

    # ------------------------------------------------------------------ frame loop

    def _run(self, ctx: Any, prompts: Prompts, frames: Iterator[Arrays]) -> Iterator[Arrays]:
        cfg = self.config
        dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[cfg.dis_preset]) if cfg.flow == "dis" else None
        prev_gray = None
        # The previous frame's masks; empty outside state.where, so the next window needs no full scan.
        state: _MaskState | None = None
        models: list[_ToolModel] = []
        self._color: _ColorModel | None = None
        for t, item in enumerate(frames):
            rgb = np.asarray(item["left"])
            h, w = rgb.shape[:2]
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            if t == 0:
                lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).astype(np.float32)
                grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 1] <= cfg.tool_max_saturation
                tool_masks, models = self._tools_frame0(ctx, prompts, lab, grey)
                tools_any = np.zeros((h, w), dtype=bool)
                for m in tool_masks:
                    tools_any |= m
                obj = self._object_frame0(ctx, prompts, rgb, lab, tools_any)
                if cfg.refine == "color":
                    self._color = _ColorModel.from_frame(rgb, obj, tools_any, cfg.color_band_px)
                state = _MaskState(obj.copy(), tool_masks, (0, 0, w, h))
                win, obj_w, tools_w = (0, 0, w, h), obj, tool_masks
            else:
                assert state is not None
                state, win, obj_w, tools_w = self._propagate(rgb, gray, prev_gray, state, models, dis)
                if not obj_w.any() and self._empty_from is None:
                    self._empty_from = t
            prev_gray = gray
            # Outputs: everything is empty outside the window, so bits and box are computed inside it.
            u0, v0, u1, v1 = win
            sl = np.s_[v0:v1, u0:u1]
            bits_w = np.zeros(obj_w.shape, dtype=np.uint8)
            any_w = obj_w.copy()
            for i, m in enumerate(tools_w):
                bits_w |= m.view(np.uint8) << np.uint8(i)
                any_w |= m
            tool_bits = np.zeros((h, w), dtype=np.uint8)
            tool_bits[sl] = bits_w
            object_mask = np.zeros((h, w), dtype=np.uint8)
            object_mask[sl] = obj_w
            box = _bbox(any_w, 0, any_w.shape)
            if box is None:
                box = (0, 0, w, h)
            else:
                m = cfg.roi_margin_px
                box = (max(box[0] + u0 - m, 0), max(box[1] + v0 - m, 0), min(box[2] + u0 + m, w),
                       min(box[3] + v0 + m, h))
            yield {
                "object_mask": object_mask,
                "tool_mask": tool_bits,
                "roi": np.asarray(box, dtype=np.int32),
            }

    def _propagate(
        self,
        rgb: np.ndarray,
        gray: np.ndarray,
        prev_gray: np.ndarray,
        state: _MaskState,
        models: list[_ToolModel],
        dis: Any,
    ) -> tuple[_MaskState, tuple[int, int, int, int], np.ndarray, list[np.ndarray]]:
        """Warp the previous frame's masks into this one and refine them.

        Everything runs on a window: the previous object and tool boxes plus ``window_margin_px`` (a mask
        cannot move out of it in one frame), so the cost follows the masks' size, not the image's.
        Returns the new state, the window ``(u0, v0, u1, v1)``, and the visible object and each tool
        inside the window (all empty outside it).
        """
        cfg = self.config
        h, w = gray.shape
        win = (0, 0, w, h)
        if cfg.window_margin_px >= 0:
            # The masks are empty outside state.where: their box is found inside it.
            p0, q0, p1, q1 = state.where
            prev_any = state.obj_full[q0:q1, p0:p1].copy()
            for m in state.tools:
                prev_any |= m[q0:q1, p0:p1]
            box = _bbox(prev_any, 0, prev_any.shape)
            if box is not None:
                m = cfg.window_margin_px
                win = (max(box[0] + p0 - m, 0), max(box[1] + q0 - m, 0), min(box[2] + p0 + m, w),
                       min(box[3] + q0 + m, h))
        u0, v0, u1, v1 = win
        sl = np.s_[v0:v1, u0:u1]
        flow = self._flow(gray[sl], prev_gray[sl], dis)
        rgb_w = np.ascontiguousarray(rgb[sl])
        # Every mask is warped by one remap of a multi-channel image (same maps, same per-channel
        # arithmetic as one remap per mask).
        prev_obj = state.obj_full[sl]
        warped_all = _warp_many([prev_obj] + [m[sl] for m in state.tools], flow)
        warped = warped_all[0]
        tools_w = [self._refine_tool(wm, model, rgb_w) for wm, model in zip(warped_all[1:], models)]
        tools_any_w = np.zeros(flow.shape[:2], dtype=bool)
        for m in tools_w:
            tools_any_w |= m
        # Visible object pixels follow the dense flow; the part hidden under a tool follows the object's
        # median motion, since the flow there is the tool's.
        seen = warped & ~tools_any_w
        if tools_any_w.any() and seen.any():
            samples = flow[seen]
            samples = samples[:: max(1, len(samples) // 4096)]  # a median needs no 10^5 samples
            motion = -np.median(samples, axis=0)  # object motion prev -> cur, pixels
            warped = np.where(tools_any_w, _shift(prev_obj, motion), warped)
        if cfg.refine == "color":
            obj_w = self._refine_object_color(rgb_w, warped, tools_any_w)
        else:
            obj_w = self._refine_object(rgb_w, warped, tools_any_w)
        new_full = np.zeros((h, w), dtype=bool)
        new_full[sl] = obj_w | (warped & tools_any_w)
        out_tools = []
        for m in tools_w:
            full = np.zeros((h, w), dtype=bool)
            full[sl] = m
            out_tools.append(full)
        return _MaskState(new_full, out_tools, win), win, obj_w, tools_w

    def _flow(self, gray: np.ndarray, prev_gray: np.ndarray, dis: Any = None) -> np.ndarray:
        """(H, W, 2) flow from the current frame to the previous one: ``prev(x + flow(x)) ~ cur(x)``."""
        if self.config.flow == "dis":
            dis = dis if dis is not None else cv2.DISOpticalFlow_create(_DIS_PRESETS[self.config.dis_preset])
            return dis.calc(np.ascontiguousarray(gray), np.ascontiguousarray(prev_gray), None)
        return cv2.calcOpticalFlowFarneback(gray, prev_gray, None, 0.5, 3, 15, 3, 5, 1.2, 0)

    # ------------------------------------------------------------------ tools

    def _tools_frame0(
        self, ctx: Any, prompts: Prompts, lab: np.ndarray, grey: np.ndarray
    ) -> tuple[list[np.ndarray], list[_ToolModel]]:
        cfg = self.config
        h, w = grey.shape
        masks, models = [], []
        for tool in prompts.tools:
            kp = tool.keypoints()
            seeds = np.zeros((h, w), dtype=np.uint8)
            base = (round(kp[2, 0]), round(kp[2, 1]))
            for tip in kp[:2]:
                cv2.line(seeds, base, (round(tip[0]), round(tip[1])), 1, max(1, cfg.seed_radius_px // 2 * 2 + 1))
            seeds = (seeds > 0) | _points_mask((h, w), kp, cfg.seed_radius_px)
            under = seeds & grey
            if not under.any():
                raise StageError(
                    f"tool {tool.name!r}: no grey/metallic pixel under its jaw prompts (HSV saturation <= "
                    f"{cfg.tool_max_saturation}); move the jaw prompts onto the tool or raise "
                    "masks.tool_max_saturation",
                    episode=ctx.episode,
                    stage=self.name,
                )
            model = _ToolModel(lab[under].mean(axis=0))
            cand = model.candidates(lab, grey, cfg.tool_color_tol)
            mask = _components_touching(cand, seeds)
            mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, _disk(1)) > 0
            masks.append(mask)
            models.append(model)
        return masks, models

    def _refine_tool(self, warped: np.ndarray, model: _ToolModel, rgb: np.ndarray) -> np.ndarray:
        """Reclassify the band around a warped tool mask with the tool's colour model.

        The colour conversions run only on the band's bounding box (tools are small next to the image).
        """
        cfg = self.config
        if not warped.any():
            return warped
        h, w = warped.shape
        u0, v0, u1, v1 = _bbox(warped, cfg.band_px + 2, (h, w))
        sl = np.s_[v0:v1, u0:u1]
        sub = rgb[sl]
        lab = cv2.cvtColor(sub, cv2.COLOR_RGB2Lab).astype(np.float32)
        grey = cv2.cvtColor(sub, cv2.COLOR_RGB2HSV)[..., 1] <= cfg.tool_max_saturation
        wsub = warped[sl]
        region = _dilate(wsub, cfg.band_px) & model.candidates(lab, grey, cfg.tool_color_tol)
        inner = _erode(wsub, 1)
        mask = _components_touching(region, inner if inner.any() else wsub)
        out = np.zeros((h, w), dtype=bool)
        out[sl] = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, _disk(1)) > 0
        return out

    # ------------------------------------------------------------------ object

    def _object_frame0(
        self, ctx: Any, prompts: Prompts, rgb: np.ndarray, lab: np.ndarray, tools_any: np.ndarray
    ) -> np.ndarray:
        cfg = self.config
        h, w = tools_any.shape
        pos = prompts.object.points_array()
        seeds = _points_mask((h, w), pos, cfg.seed_radius_px) & ~tools_any
        neg = _points_mask((h, w), prompts.object.negative_array(), cfg.seed_radius_px)
        gc = np.full((h, w), cv2.GC_BGD, dtype=np.uint8)
        if prompts.object.box is not None:
            u0, v0, u1, v1 = prompts.object.box
            r0, r1 = max(int(np.floor(v0)), 0), min(int(np.ceil(v1)) + 1, h)
            c0, c1 = max(int(np.floor(u0)), 0), min(int(np.ceil(u1)) + 1, w)
            gc[r0:r1, c0:c1] = cv2.GC_PR_FGD
        else:
            gc[:] = cv2.GC_PR_BGD
            if seeds.any():
                mean = lab[seeds].mean(axis=0)
                near = np.linalg.norm(lab - mean, axis=-1) <= cfg.object_color_tol
                gc[_components_touching(near & ~tools_any, seeds)] = cv2.GC_PR_FGD
        gc[neg | tools_any] = cv2.GC_BGD
        gc[seeds] = cv2.GC_FGD
        fg0 = (gc == cv2.GC_PR_FGD) | (gc == cv2.GC_FGD)
        crop = _bbox(fg0, cfg.grabcut_margin_px, (h, w))
        if crop is not None and prompts.object.box is None:
            gc[gc == cv2.GC_PR_BGD] = cv2.GC_BGD  # outside the window nothing is relabelled
            u0, v0, u1, v1 = crop
            win = gc[v0:v1, u0:u1]
            win[win == cv2.GC_BGD] = cv2.GC_PR_BGD
            win[(neg | tools_any)[v0:v1, u0:u1]] = cv2.GC_BGD
        mask = self._grabcut(rgb, gc, crop=crop)
        mask &= ~tools_any
        if seeds.any():
            kept = _components_touching(mask, seeds)
            mask = kept if kept.any() else mask
        if int(mask.sum()) < cfg.min_object_px:
            raise StageError(
                f"the object prompt (points {pos.round(1).tolist()}"
                + (f", box {list(prompts.object.box)}" if prompts.object.box is not None else "")
                + f") yields an empty object mask ({int(mask.sum())} px) at frame 0; move the prompt onto "
                "the object (clicks inside it, a box around it, not on a tool)",
                episode=ctx.episode,
                stage=self.name,
            )
        prompts.check_object_mask(mask)
        return mask

    def _refine_object_color(self, rgb: np.ndarray, warped: np.ndarray, tools_any: np.ndarray) -> np.ndarray:
        """Relabel the band of ``color_band_px`` around the warped object mask with the colour histograms.

        A band pixel is object when ``log p(c | object) - log p(c | background)`` plus ``color_prior`` times
        its warped label (+1 object, -1 background) is positive; pixels deeper inside stay object, pixels
        farther out background. The histograms then move towards this frame's labels by ``color_update``.
        """
        cfg = self.config
        if not warped.any():
            return warped
        assert self._color is not None
        idx = _ColorModel.index(rgb)
        inner = _erode(warped, cfg.color_band_px)
        outer = _dilate(warped, cfg.color_band_px)
        # Only the band between inner and outer is relabelled: score just its pixels.
        band = outer & ~inner
        score = self._color.llr(idx[band]) + np.where(warped[band], cfg.color_prior, -cfg.color_prior)
        mask = inner.copy()
        mask[band] = score > 0
        mask &= ~tools_any
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, _disk(1)).astype(bool) & outer & ~tools_any
        mask = _components_touching(mask, warped & mask) if mask.any() else mask
        if cfg.color_update > 0 and mask.any():
            self._color.update(idx, mask, tools_any, cfg.color_band_px, cfg.color_update)
        return mask

    def _refine_object(self, rgb: np.ndarray, warped: np.ndarray, tools_any: np.ndarray) -> np.ndarray:
        """GrabCut restricted to a band of ``band_px`` around the warped object mask."""
        cfg = self.config
        if not warped.any():
            return warped
        sure_fg = _erode(warped, cfg.band_px) & ~tools_any
        outer = _dilate(warped, cfg.band_px)
        gc = np.full(warped.shape, cv2.GC_BGD, dtype=np.uint8)
        gc[outer] = cv2.GC_PR_BGD
        gc[warped] = cv2.GC_PR_FGD
        gc[sure_fg] = cv2.GC_FGD
        gc[tools_any] = cv2.GC_BGD
        mask = self._grabcut(rgb, gc, crop=_bbox(outer, 2 * cfg.band_px + 2, warped.shape))
        mask &= ~tools_any
        return _components_touching(mask, warped & mask) if mask.any() else mask

    def _grabcut(self, rgb: np.ndarray, gc: np.ndarray, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """GrabCut with an initial label image (cv2.GC_*); returns the (probable) foreground as bool."""
        h, w = gc.shape
        u0, v0, u1, v1 = crop if crop is not None else (0, 0, w, h)
        sub = np.ascontiguousarray(gc[v0:v1, u0:u1])
        img = np.ascontiguousarray(rgb[v0:v1, u0:u1])
        fg = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
        bg = (sub == cv2.GC_BGD) | (sub == cv2.GC_PR_BGD)
        out = np.zeros((h, w), dtype=bool)
        if not fg.any():
            return out
        if bg.any() and fg.sum() >= 2 and bg.sum() >= 2:
            bgd = np.zeros((1, 65), np.float64)
            fgd = np.zeros((1, 65), np.float64)
            # GrabCut seeds its colour models with k-means++, which draws from OpenCV's per-thread RNG:
            # without a reset, an episode's masks would depend on the episodes the process ran before it
            # (and so on --workers). Seed 0 restores a fresh thread's state (OpenCV maps 0 to its default).
            cv2.setRNGSeed(0)
            try:
                cv2.grabCut(img, sub, None, bgd, fgd, self.config.grabcut_iters, cv2.GC_INIT_WITH_MASK)
            except cv2.error:
                pass  # degenerate colour statistics (e.g. a flat image): keep the initial labels
        out[v0:v1, u0:u1] = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
        return out


def _shift(mask: np.ndarray, duv: np.ndarray) -> np.ndarray:
    """Translate a bool mask by ``duv`` = (du, dv) pixels (bilinear, threshold 0.5)."""
    h, w = mask.shape
    M = np.float32([[1, 0, duv[0]], [0, 1, duv[1]]])
    return cv2.warpAffine(mask.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR) > 0.5


def _flow_maps(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (x + flow_x, y + flow_y) of a backward flow (current -> previous), float32."""
    h, w = flow.shape[:2]
    mx = flow[..., 0] + np.arange(w, dtype=np.float32)[None, :]
    my = flow[..., 1] + np.arange(h, dtype=np.float32)[:, None]
    return mx, my


def _warp(mask: np.ndarray, flow: np.ndarray | tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Warp a previous-frame bool mask into the current frame with backward flow (current -> previous).

    ``flow``: the (H, W, 2) flow, or its :func:`_flow_maps` (computed once for several masks).
    """
    mx, my = _flow_maps(flow) if isinstance(flow, np.ndarray) else flow
    out = cv2.remap(mask.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out > 0.5


def _warp_many(masks: list[np.ndarray], flow: np.ndarray) -> list[np.ndarray]:
    """:func:`_warp` of several same-sized masks, four per ``cv2.remap`` call (channels of one image).

    The maps are converted to OpenCV's fixed-point form once; ``remap`` does the same conversion
    internally for float maps and interpolates each channel alike, so the result equals :func:`_warp`
    of each mask.
    """
    mx, my = _flow_maps(flow)
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    out: list[np.ndarray] = []
    for i in range(0, len(masks), 4):
        group = masks[i:i + 4]
        img = np.stack(group, axis=-1).astype(np.float32) if len(group) > 1 else group[0].astype(np.float32)
        res = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0.5
        out.extend([res] if res.ndim == 2 else [res[..., k] for k in range(res.shape[-1])])
    return out


def frame_array(item: Mapping[str, Any], inputs: Mapping[str, Arrays], slot: str, name: str, t: int) -> np.ndarray:
    """Frame ``t``'s slice of the upstream per-frame array ``<slot>.<name>`` inside a FrameStage.

    The runner puts it in the frame item under ``"<slot>.<name>"``; when it does not (e.g. a test that
    passes whole arrays), the whole ``inputs[slot][name]`` is indexed at ``t``.
    """
    key = f"{slot}.{name}"
    if key in item:
        return np.asarray(item[key])
    try:
        return np.asarray(inputs[slot][name][t])
    except (KeyError, IndexError):
        raise StageError(f"input {key} is missing for frame {t}; run the {slot} stage first") from None
