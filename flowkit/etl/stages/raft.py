"""Learned optical flow (torchvision's RAFT) behind two stages: ``disparity: raft`` and ``tracks2d: raft``.

The model is torchvision's RAFT (``torchvision.models.optical_flow.raft_small`` / ``raft_large``), always
built with ``weights=None`` and loaded from a local checkpoint (``checkpoint``): nothing is downloaded at run
time. The official weights are plain state dicts a user downloads once from https://download.pytorch.org/models/
(``raft_small_C_T_V2-01064c6d.pth``: ``Raft_Small_Weights.C_T_V2``; ``raft_large_C_T_SKHT_V2-ff5fadd5.pth``:
``Raft_Large_Weights.C_T_SKHT_V2``). The checkpoint's sha256 is part of each stage's cache key
(:meth:`~flowkit.etl.stage.Stage.external_files`).

:func:`load_raft` builds the model once per process for a (file, model, device); :class:`RaftFlow` is the
facade the stages call: RGB uint8 in, flow in pixels out. Images are normalised as torchvision's
``OpticalFlow`` transform does ([-1, 1], float32, RGB), padded to a multiple of 8 (and to at least 128 px, the
smallest size RAFT's correlation pyramid accepts) by replicating the last row/column, and the flow is cropped back.

``disparity: raft``: ``disparity_px = -flow_x`` of the left->right flow. A pixel is valid when the disparity is
positive, ``|flow_y| <= max_vertical_px`` (the pair is rectified: a match off the row is a mismatch), its match
lies inside the matched crop, and the left-right check passes: the right->left flow gives the right-view
disparity ``d_r = flow_x``, and ``|d_l(x, y) - d_r(x - d_l, y)| <= lr_max_diff_px`` (``d_r`` sampled bilinearly on
the same row). With masks in the pipeline (``use_roi``), matching runs on one crop: the union of the object's and
tools' boxes (as ``disparity: sgbm``'s ``component_boxes``) grown by ``roi_margin_px`` and widened to the left by
the largest disparity at ``roi_near_mm`` (so the matches of the box's pixels are in the crop); pixels outside the
boxes are invalid. Same outputs as ``sgbm``: ``disparity_px`` (H, W) float32 NaN where invalid, ``valid`` (H, W)
bool.

``tracks2d: raft``: frame-to-frame chaining of forward flow, sampled bilinearly at each point; a point is lost
when the forward-backward error (forward flow at the point, backward flow at its new position) exceeds
``fb_max_px``, it leaves the image, or (queries only, as ``lk``) the tool mask, dilated by ``tool_margin_px``, covers
its new or its previous position. A lost point stays lost (no re-acquisition: unlike ``lk`` there is no NCC
template search; use ``tracks2d: lk`` when queries must come back after an occlusion). Jaw keypoints are chained
the same way, without the tool-mask check and without ``lk``'s silhouette jaw detection. Same outputs as ``lk``.

Both stages are causal (frame by frame) with ``batch_size: 1`` (default); ``batch_size > 1`` reads that many
frames ahead before yielding (more throughput on a GPU) and is then for the offline runner only.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, StageError
from flowkit.etl.learned import (
    check_device_name,
    checkpoint_files,
    checkpoint_path,
    load_into,
    load_state_dict,
    resolve_device,
)
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, FrameStage, StageConfig, StageOutput

MODELS = ("raft_small", "raft_large")

#: How to get the official weights, for the errors of a missing checkpoint.
WEIGHTS_HINT = ("download the torchvision weights once, e.g. https://download.pytorch.org/models/raft_small_C_T_V2-01064c6d.pth "
                "(model raft_small) or https://download.pytorch.org/models/raft_large_C_T_SKHT_V2-ff5fadd5.pth "
                "(model raft_large)")

_CACHE: dict[tuple[str, int, int, str, str], RaftFlow] = {}


class RaftFlow:
    """A loaded RAFT on one device: :meth:`flow` maps image pairs to optical flow in pixels."""

    def __init__(self, net: Any, device: str, model: str):
        self.net, self.device, self.model = net, device, model

    def flow(self, image1: np.ndarray, image2: np.ndarray, num_flow_updates: int) -> np.ndarray:
        """Flow from ``image1`` to ``image2``.

        Args:
            image1, image2: (B, H, W, 3) uint8 RGB, any H and W (padded internally to a multiple of 8, at
                least 128).
            num_flow_updates: RAFT's recurrent refinement steps (torchvision's default 12; fewer is cheaper).

        Returns:
            (B, H, W, 2) float32, pixels, (du, dv): the pixel (u, v) of ``image1`` is at (u + du, v + dv) in ``image2``.
        """
        import torch
        import torch.nn.functional as F

        h, w = image1.shape[1:3]
        # A multiple of 8, and at least 8 * 2 * 2^(levels - 1) px (128 for torchvision's 4 levels): the coarsest
        # level of the correlation pyramid needs two cells.
        least = 16 * 2 ** (int(getattr(self.net.corr_block, "num_levels", 4)) - 1)
        ph, pw = max(least, h + (-h) % 8) - h, max(least, w + (-w) % 8) - w

        def prep(x: np.ndarray) -> torch.Tensor:
            t = torch.from_numpy(np.ascontiguousarray(x)).to(self.device).permute(0, 3, 1, 2).float()
            t = t * (2.0 / 255.0) - 1.0  # torchvision OpticalFlow: [0, 1] -> [-1, 1]
            return F.pad(t, (0, pw, 0, ph), mode="replicate") if ph or pw else t

        with torch.inference_mode():
            out = self.net(prep(image1), prep(image2), num_flow_updates=num_flow_updates)[-1]
        return out[:, :, :h, :w].permute(0, 2, 3, 1).float().cpu().numpy()


def load_raft(stage: str, checkpoint: str, model: str, device: str) -> RaftFlow:
    """RAFT ``model`` with the weights of the local ``checkpoint`` on ``device`` (auto/cpu/cuda), eval mode.

    Cached per process by (file, size, mtime, model, device): an extraction of many episodes loads it once, and
    a checkpoint replaced on disk is loaded again. Errors (:class:`~flowkit.errors.PluginUnavailableError`) name
    ``<stage>.checkpoint``, ``<stage>.model`` or ``<stage>.device`` and the fix.
    """
    if model not in MODELS:
        raise ConfigError(f"{stage}.model must be one of {list(MODELS)}, got {model!r}")
    path = checkpoint_path(stage, "raft", checkpoint, WEIGHTS_HINT)
    dev = resolve_device(device, stage)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, model, dev)
    if key not in _CACHE:
        from torchvision.models import optical_flow

        state = load_state_dict(path, stage)
        net = getattr(optical_flow, model)(weights=None, progress=False)
        load_into(net, state, path, stage, model)
        while len(_CACHE) >= 2:  # the disparity's and the tracker's models; an older one is dropped
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = RaftFlow(net.eval().to(dev), dev, model)
    return _CACHE[key]


def _check_common(owner: str, model: str, device: str, num_flow_updates: int, batch_size: int) -> None:
    if model not in MODELS:
        raise ConfigError(f"{owner}.model must be one of {list(MODELS)}, got {model!r}")
    check_device_name(owner, device)
    if num_flow_updates < 1:
        raise ConfigError(f"{owner}.num_flow_updates must be >= 1, got {num_flow_updates!r}")
    if batch_size < 1:
        raise ConfigError(f"{owner}.batch_size must be >= 1, got {batch_size!r}")


def _batches(frames: Iterator[Arrays], n: int) -> Iterator[list[Arrays]]:
    """Lists of up to ``n`` consecutive frames; with ``n == 1`` one frame is read at a time (causal)."""
    batch: list[Arrays] = []
    for item in frames:
        batch.append(item)
        if len(batch) == n:
            yield batch
            batch = []
    if batch:
        yield batch


def _sample(field: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` (H, W, C) float32 at pixel coordinates ``u``, ``v`` (any equal shapes);
    coordinates outside are clamped to the border."""
    mx, my = np.asarray(u, np.float32), np.asarray(v, np.float32)
    h, w, c = field.shape
    if mx.ndim == 2:  # a dense map (the left-right check): OpenCV's remap
        out = cv2.remap(field, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(*mx.shape, c)
    x, y = np.clip(mx, 0, w - 1), np.clip(my, 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    return ((1 - fy) * ((1 - fx) * field[y0, x0] + fx * field[y0, x1])
            + fy * ((1 - fx) * field[y1, x0] + fx * field[y1, x1])).astype(np.float32)


# ---------------------------------------------------------------------------------------------- disparity


@dataclass(frozen=True, kw_only=True)
class _RaftModelConfig(StageConfig):
    """The fields both RAFT stages give their model (weights, architecture, device, refinement steps)."""

    checkpoint: str = ""
    """Path of the torchvision RAFT weights (e.g. raft_small_C_T_V2-01064c6d.pth); its sha256 keys the cache."""
    model: str = "raft_small"
    """Architecture the checkpoint was trained for: raft_small or raft_large."""
    device: str = "auto"
    """Torch device: auto (CUDA when torch sees a GPU, else CPU), cpu, cuda or cuda:N."""
    num_flow_updates: int = 12
    """RAFT's recurrent refinement steps (torchvision's default 12); fewer is cheaper and coarser."""


@dataclass(frozen=True, kw_only=True)
class RaftDisparityConfig(_RaftModelConfig):
    """RAFT optical flow on the rectified pair, with a left-right check (module docstring)."""

    pixel_fields = ("roi_margin_px",)

    batch_size: int = 1
    """Frames per model call (each is two pairs, left->right and right->left). 1 is causal (online); more reads
    ahead (offline runner only) and pays on a GPU."""
    lr_max_diff_px: float = 1.0
    """Largest |d_left(x) - d_right(x - d_left)| of a valid pixel, pixels."""
    max_vertical_px: float = 1.0
    """Largest |flow_y| of a valid pixel, pixels: the pair is rectified, a match off the row is a mismatch."""
    min_disparity_px: float = 0.0
    """Disparities at or below this are invalid, pixels (0: only positive disparities are kept)."""
    use_roi: bool = True
    """Match only a crop around the masks (object and tools) when the pipeline has a masks stage."""
    roi_margin_px: int = 16
    """Margin added around each mask box, pixels."""
    roi_near_mm: float = 30.0
    """Nearest depth the crop must cover, millimetres: the crop extends left of the boxes by fx * B / near (the
    largest disparity), so that the match of every box pixel is inside it."""

    def __post_init__(self) -> None:
        _check_common("disparity", self.model, self.device, self.num_flow_updates, self.batch_size)
        for n in ("lr_max_diff_px", "max_vertical_px", "roi_near_mm"):
            if not getattr(self, n) > 0:
                raise ConfigError(f"disparity.{n} must be > 0, got {getattr(self, n)!r}")
        if self.min_disparity_px < 0 or self.roi_margin_px < 0:
            raise ConfigError(f"disparity.min_disparity_px and roi_margin_px must be >= 0, got "
                              f"{self.min_disparity_px!r}, {self.roi_margin_px!r}")


def disparity_from_flows(flow_lr: np.ndarray, flow_rl: np.ndarray, cfg: RaftDisparityConfig) -> tuple[np.ndarray, np.ndarray]:
    """Disparity and validity of one rectified pair from its two flows (module docstring).

    Args:
        flow_lr: (H, W, 2) float32, left->right flow, pixels; flow_rl: (H, W, 2) right->left.

    Returns:
        disparity_px: (H, W) float32, ``-flow_lr_x``, NaN where invalid; valid: (H, W) bool.
    """
    h, w = flow_lr.shape[:2]
    d_l = -flow_lr[..., 0]
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    xr = uu - d_l
    # right-view disparity: a right pixel x matches the left pixel x + d_r, so d_r = flow_rl_x
    d_r = _sample(np.ascontiguousarray(flow_rl[..., :1]), xr, vv)[..., 0]
    valid = ((d_l > cfg.min_disparity_px) & (np.abs(flow_lr[..., 1]) <= cfg.max_vertical_px)
             & (xr >= 0) & (xr <= w - 1) & (np.abs(d_l - d_r) <= cfg.lr_max_diff_px) & np.isfinite(d_l))
    return np.where(valid, d_l, np.nan).astype(np.float32), valid


CROP_MIN_PX = 128
"""Smallest matched crop side, pixels: RAFT's smallest input (a smaller crop is grown with image context)."""
CROP_STEP_PX = 32
"""Matched crop sides are multiples of this, pixels (fewer distinct shapes for torch)."""


def grow_crop(crop: tuple[int, int, int, int], w: int, h: int, least_px: int | None = None,
              step_px: int | None = None) -> tuple[int, int, int, int]:
    """``crop`` (u0, v0, u1, v1) grown inside the ``w x h`` image to at least ``least_px`` per side (RAFT's
    smallest input: image context instead of replicated edge pixels) and to a multiple of ``step_px`` (fewer
    distinct input shapes, each of which costs torch a first call), centred on the crop where the image allows."""
    least_px = CROP_MIN_PX if least_px is None else least_px
    step_px = CROP_STEP_PX if step_px is None else step_px
    u0, v0, u1, v1 = crop
    if u1 <= u0 or v1 <= v0:
        return crop

    def grow(a: int, b: int, size: int) -> tuple[int, int]:
        want = min(size, max(least_px, -(-(b - a) // step_px) * step_px))
        extra = want - (b - a)
        a = max(0, a - extra // 2)
        b = min(size, a + want)
        return max(0, b - want), b

    u0, u1 = grow(u0, u1, w)
    v0, v1 = grow(v0, v1, h)
    return u0, v0, u1, v1


def _right_crop(frame: Mapping[str, Any], box: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = box
    region = getattr(frame, "right_region", None)
    return np.asarray(region(x0, y0, x1, y1) if region is not None else np.asarray(frame["right"])[y0:y1, x0:x1])


class _RaftStage(FrameStage):
    """What both RAFT stages share: causal with ``batch_size`` 1, the checkpoint in the cache key."""

    causal = True  # with batch_size 1 (module docstring)

    def online_problem(self) -> str | None:
        """``batch_size > 1`` reads frames ahead: not for the online driver."""
        if self.config.batch_size > 1:
            return (f"{self.name}.batch_size = {self.config.batch_size} reads frames ahead; "
                    f"set --set {self.name}.batch_size=1 for online perception")
        return None

    def external_files(self, ctx: Any) -> list[Path]:
        """The checkpoint: its sha256 is part of the cache key."""
        return checkpoint_files(self.config.checkpoint)


@register_stage
class RaftDisparityStage(_RaftStage):
    """``disparity: raft``: torchvision RAFT flow left->right and right->left, left-right checked."""

    name = "disparity"
    impl = "raft"
    version = "1"
    config_cls = RaftDisparityConfig
    inputs = ("frames",)
    optional_inputs = ("masks",)
    outputs = ("disparity_px", "valid")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Disparity of each rectified pair; loads the model first (refusals before the first frame)."""
        cfg = self.config
        net = load_raft(self.name, cfg.checkpoint, cfg.model, cfg.device)
        self._stats = {"valid_pixels": 0, "matched_pixels": 0, "frames": 0}
        self._device = net.device
        pad_left = None
        if ctx is not None and getattr(ctx, "rect", None) is not None:
            fb_px_m = float(ctx.rect.K_rect[0, 0]) * float(ctx.rect.baseline_m)
            pad_left = math.ceil(fb_px_m / (cfg.roi_near_mm * 1e-3)) + 1
        return self._run(net, frames, pad_left)

    def _boxes(self, frame: Mapping[str, Any], h: int, w: int) -> list[tuple[int, int, int, int]] | None:
        """The frame's mask boxes (x0, y0, x1, y1), or None to match the whole image."""
        from flowkit.etl.stages.disparity import component_boxes

        cfg = self.config
        if not cfg.use_roi:
            return None
        if "masks.object_mask" in frame:
            tools = frame.get("masks.tool_mask", np.zeros_like(frame["masks.object_mask"]))
            return component_boxes(np.asarray(frame["masks.object_mask"]), np.asarray(tools), cfg.roi_margin_px)
        if "masks.roi" in frame:
            x0, y0, x1, y1 = (int(v) for v in frame["masks.roi"])
            m = cfg.roi_margin_px
            return [(max(0, x0 - m), max(0, y0 - m), min(w, x1 + m), min(h, y1 + m))]
        return None

    def _run(self, net: RaftFlow, frames: Iterator[Arrays], pad_left: int | None) -> Iterator[Arrays]:
        cfg = self.config
        for batch in _batches(frames, cfg.batch_size):
            h, w = np.asarray(batch[0]["left"]).shape[:2]
            boxes = [self._boxes(f, h, w) for f in batch]
            if any(b is None for b in boxes):
                crop = (0, 0, w, h)
            else:  # one crop for the batch: the union of every box, widened left by the largest disparity
                allb = [b for bs in boxes for b in bs]
                if not allb:
                    crop = (0, 0, 0, 0)
                else:
                    x0, y0 = min(b[0] for b in allb), min(b[1] for b in allb)
                    x1, y1 = max(b[2] for b in allb), max(b[3] for b in allb)
                    crop = grow_crop((0 if pad_left is None else max(0, x0 - pad_left), y0, x1, y1), w, h)
            cx0, cy0, cx1, cy1 = crop
            outs = []
            if cx1 - cx0 >= 8 and cy1 - cy0 >= 8:
                lefts = np.stack([np.asarray(f["left"])[cy0:cy1, cx0:cx1] for f in batch])
                rights = np.stack([_right_crop(f, crop) for f in batch])
                flows = net.flow(np.concatenate([lefts, rights]), np.concatenate([rights, lefts]), cfg.num_flow_updates)
                n = len(batch)
                outs = [disparity_from_flows(flows[i], flows[n + i], cfg) for i in range(n)]
            for i, f in enumerate(batch):
                disp = np.full((h, w), np.nan, np.float32)
                if outs:
                    disp[cy0:cy1, cx0:cx1] = outs[i][0]
                    if boxes[i] is not None:
                        inside = np.zeros((h, w), bool)
                        for x0, y0, x1, y1 in boxes[i]:
                            inside[y0:y1, x0:x1] = True
                        disp[~inside] = np.nan
                valid = np.isfinite(disp)
                self._stats["valid_pixels"] += int(valid.sum())
                self._stats["matched_pixels"] += (cx1 - cx0) * (cy1 - cy0) if outs else 0
                self._stats["frames"] += 1
                yield {"disparity_px": disp, "valid": valid}

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Counts of valid and matched pixels, the model and the device it ran on."""
        cfg = self.config
        meta = {**getattr(self, "_stats", {}), "model": cfg.model, "num_flow_updates": cfg.num_flow_updates,
                "device": getattr(self, "_device", None)}
        return {}, StageOutput(meta=meta)


# ---------------------------------------------------------------------------------------------- tracks2d

#: Checks of :class:`TracksRaft`, in order; a lost query counts under the first it fails.
_LOSS_REASONS = ("forward_backward", "left_image", "tool_mask")


@dataclass(frozen=True, kw_only=True)
class TracksRaftConfig(_RaftModelConfig):
    """Chained RAFT frame-to-frame flow with a forward-backward check (module docstring)."""

    batch_size: int = 1
    """Frame pairs per model call (each is two flows, forward and backward). 1 is causal (online); more reads
    ahead (offline runner only) and pays on a GPU."""
    fb_max_px: float = 1.0
    """Largest forward-backward error of a kept point, pixels."""
    tool_margin_px: int = 0
    """A query within this many pixels of a tool mask counts as occluded, pixels (0: only under the mask)."""

    def __post_init__(self) -> None:
        _check_common("tracks2d", self.model, self.device, self.num_flow_updates, self.batch_size)
        if not self.fb_max_px > 0:
            raise ConfigError(f"tracks2d.fb_max_px must be > 0, got {self.fb_max_px!r}")
        if self.tool_margin_px < 0:
            raise ConfigError(f"tracks2d.tool_margin_px must be >= 0, got {self.tool_margin_px!r}")


def chain_points(uv: np.ndarray, visible: np.ndarray, flow_fw: np.ndarray, flow_bw: np.ndarray, fb_max_px: float,
                 occluder: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One frame step of the chained tracker.

    Args:
        uv: (M, 2) float64 positions at frame t-1, pixels (NaN where lost); visible: (M,) bool.
        flow_fw: (H, W, 2) float32 flow t-1 -> t; flow_bw: (H, W, 2) flow t -> t-1, pixels.
        occluder: (H, W) bool tool mask at t, or None; a point it covers at t or at t-1 is lost.

    Returns:
        (M, 2) new positions (NaN where lost), (M,) visibility, and per check (``_LOSS_REASONS``) the (M,) bool
        of the visible points that passed it.
    """
    from flowkit.etl.stages.tracks2d import _in_mask, _inside

    h, w = flow_fw.shape[:2]
    idx = np.flatnonzero(visible)
    new = np.full_like(uv, np.nan, dtype=np.float64)
    vis = np.zeros_like(visible)
    checks: dict[str, np.ndarray] = {}
    if idx.size == 0:
        return new, vis, checks
    p0 = uv[idx]
    p1 = p0 + _sample(flow_fw, p0[:, 0], p0[:, 1]).astype(np.float64)
    back = p1 + _sample(flow_bw, p1[:, 0], p1[:, 1]).astype(np.float64)
    checks["forward_backward"] = np.linalg.norm(back - p0, axis=1) <= fb_max_px
    checks["left_image"] = _inside(p1, w, h)
    if occluder is not None:
        checks["tool_mask"] = ~_in_mask(occluder, p1) & ~_in_mask(occluder, p0)
    ok = np.logical_and.reduce(list(checks.values()))
    new[idx[ok]] = p1[ok]
    vis[idx[ok]] = True
    return new, vis, checks


@register_stage
class TracksRaft(_RaftStage):
    """``tracks2d: raft``: chained RAFT flow, forward-backward check, tool-occlusion loss; same outputs as ``lk``."""

    name = "tracks2d"
    impl = "raft"
    version = "1"
    config_cls = TracksRaftConfig
    inputs = ("frames", "masks", "queries", "prompts")
    outputs = ("tracks_uv", "visible", "tool_kp_uv", "tool_kp_visible")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Track ``queries.queries_uv`` (K, 2) and the prompts' jaw keypoints; loads the model first."""
        from flowkit.etl.stages.masks import rectified_prompts

        cfg = self.config
        net = load_raft(self.name, cfg.checkpoint, cfg.model, cfg.device)
        prompts = rectified_prompts(ctx, self.name)
        queries = np.asarray(inputs["queries"]["queries_uv"], dtype=np.float64).reshape(-1, 2)
        if queries.shape[0] == 0:
            raise StageError("queries.queries_uv is empty; rerun the queries stage", episode=ctx.episode, stage=self.name)
        tool_kp0 = np.stack([t.keypoints() for t in prompts.tools]) if prompts.tools else np.zeros((0, 3, 2))
        self._all_lost: list[int] = []
        self._lost_by = dict.fromkeys(_LOSS_REASONS, 0)
        self._num_frames = 0
        self._device = net.device
        return self._run(ctx, net, inputs, frames, queries, np.asarray(tool_kp0, np.float64))

    def _run(self, ctx: Any, net: RaftFlow, inputs: Mapping[str, Arrays], frames: Iterator[Arrays],
             queries: np.ndarray, tool_kp0: np.ndarray) -> Iterator[Arrays]:
        from flowkit.etl.stages.masks import frame_array
        from flowkit.etl.stages.tracks2d import _in_mask, _inside

        cfg = self.config
        n_tools = tool_kp0.shape[0]
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.tool_margin_px + 1,) * 2)
        state: dict[str, np.ndarray] = {}
        t = 0

        def step(item: Mapping[str, Any], fw: np.ndarray | None, bw: np.ndarray | None) -> Arrays:
            nonlocal t
            tools = frame_array(item, inputs, "masks", "tool_mask", t) > 0
            near = cv2.dilate(tools.astype(np.uint8), kernel) > 0 if cfg.tool_margin_px else tools
            h, w = tools.shape
            if fw is None:  # frame 0: the queries off the tools, the keypoints inside the image
                q_vis = _inside(queries, w, h, -0.5) & ~_in_mask(near, queries)
                if not q_vis.any():
                    raise StageError("every query is covered by a tool or outside the image at frame 0; rerun "
                                     "queries with the tool masks, or move the prompts", episode=ctx.episode,
                                     stage=self.name)
                kp_flat = tool_kp0.reshape(-1, 2)
                kp_vis = _inside(kp_flat, w, h, -0.5)
                state.update(q_uv=np.where(q_vis[:, None], queries, np.nan), q_vis=q_vis,
                             kp_uv=np.where(kp_vis[:, None], kp_flat, np.nan), kp_vis=kp_vis)
            else:
                was = state["q_vis"]
                q_uv, q_vis, checks = chain_points(state["q_uv"], was, fw, bw, cfg.fb_max_px, near)
                failed = ~q_vis[was]
                for reason in _LOSS_REASONS:  # counted under the first check failed
                    if reason in checks:
                        self._lost_by[reason] += int((failed & ~checks[reason]).sum())
                        failed &= checks[reason]
                kp_uv, kp_vis, _ = chain_points(state["kp_uv"], state["kp_vis"], fw, bw, cfg.fb_max_px)
                state.update(q_uv=q_uv, q_vis=q_vis, kp_uv=kp_uv, kp_vis=kp_vis)
            if not state["q_vis"].any():
                self._all_lost.append(t)
            self._num_frames += 1
            t += 1
            return {
                "tracks_uv": state["q_uv"].astype(np.float32),
                "visible": state["q_vis"].copy(),
                "tool_kp_uv": state["kp_uv"].reshape(n_tools, 3, 2).astype(np.float32),
                "tool_kp_visible": state["kp_vis"].reshape(n_tools, 3).copy(),
            }

        frames = iter(frames)
        first = next(frames, None)
        if first is None:
            return
        yield step(first, None, None)
        prev = np.asarray(first["left"])
        for batch in _batches(frames, cfg.batch_size):
            imgs = [np.asarray(f["left"]) for f in batch]
            firsts, seconds = np.stack([prev] + imgs[:-1]), np.stack(imgs)
            # one call: the forward flows t-1 -> t, then the backward flows t -> t-1
            flows = net.flow(np.concatenate([firsts, seconds]), np.concatenate([seconds, firsts]), cfg.num_flow_updates)
            n = len(batch)
            for j, item in enumerate(batch):
                yield step(item, flows[j], flows[n + j])
            prev = imgs[-1]

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Losses by reason, the model and device; a warning naming the frames where every query is lost."""
        from flowkit.etl.stages.tracks2d import _runs

        warnings = []
        if getattr(self, "_all_lost", None):
            warnings.append(f"episode {ctx.episode}: every query is lost at frames {_runs(self._all_lost)} (tool "
                            "occlusion or tracking failure; tracks2d: raft does not re-acquire lost points); those "
                            "frames have no flow or contact evidence")
        meta = {"lost_by_reason": dict(getattr(self, "_lost_by", {})), "frames": getattr(self, "_num_frames", 0),
                "model": self.config.model, "num_flow_updates": self.config.num_flow_updates,
                "device": getattr(self, "_device", None)}
        return {}, StageOutput(meta=meta, warnings=warnings)
