"""Stage ``masks: sam2``: SAM 2's video predictor, prompted on frame 0 and propagated through the episode.

Same outputs as ``masks: classical`` (:mod:`flowkit.etl.stages.masks`): ``object_mask`` (H, W) uint8,
``tool_mask`` (H, W) uint8 bit field (bit ``i`` = tool ``i`` in prompt order), ``roi`` (4,) int32, per frame
of the left rectified image.

The model comes from the ``sam2`` module and a local checkpoint: nothing is downloaded. Meta publishes SAM 2
on GitHub only (``pip install 'git+https://github.com/facebookresearch/sam2.git'``); flowkit's ``make install``
installs PyPI's ``sam2`` 1.1.0, a third-party build of that code, with ``SAM2_BUILD_CUDA=0`` so that the path is
tested where only the package index is reachable. Only the module API the two share is used. The model config
is a config of the installed package (``configs/sam2.1/sam2.1_hiera_l.yaml``, the default, matches
``sam2.1_hiera_large.pt``) or a path to a YAML file of the same layout (the tests build a tiny one). It is
built the way ``sam2.build_sam.build_sam2_video_predictor`` builds it (the same overrides), but from the file
through OmegaConf and ``hydra.utils.instantiate`` rather than hydra's config search, so a config outside the
package works (importing ``sam2`` still initialises hydra's config module, as it always does); the checkpoint
is loaded with ``weights_only=True`` and a strict key match, and a checkpoint of another size is refused with
the field to change.

Prompts (rectified): the object gets its positive clicks, negative clicks and box as object id 1, and, with
``cross_negatives``, the tools' jaw keypoints as negative clicks; tool ``i`` gets its three jaw keypoints as
positive clicks, object id ``2 + i``. A pixel claimed by a tool is not object. SAM 2 needs the whole clip
(``init_state`` reads a folder of frames), so this stage is offline only (``causal = False``; the online
driver refuses it).

Cache: the checkpoint, the model config file and SAM 2's own code that runs (its video predictor module and,
when built, its compiled extension, which turns hole filling on) are :meth:`external_files`, so their sha256 is
part of the stage's cache key: new weights, another config or another SAM 2 build recompute the masks and
everything after them.
"""

from __future__ import annotations

import contextlib
import functools
import shutil
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, PluginUnavailableError, StageError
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
from flowkit.etl.stages.masks import _bbox, rectified_prompts_and_warnings

WEIGHTS_HELP = (
    "download a SAM 2.1 checkpoint (e.g. https://dl.fbaipublicfiles.com/segment_anything_2/092824/"
    "sam2.1_hiera_large.pt; docs/extraction.md, 'masks: sam2')"
)

_MAX_TOOLS = 8  # tool_mask is a uint8 bit field


@dataclass(frozen=True, kw_only=True)
class MasksSam2Config(StageConfig):
    """SAM 2 video predictor from a local checkpoint."""

    checkpoint: str = ""
    """Path of the SAM 2 checkpoint (``sam2.1_hiera_large.pt`` for the default ``model_cfg``)."""
    model_cfg: str = "configs/sam2.1/sam2.1_hiera_l.yaml"
    """The model config matching the checkpoint: a config of the installed ``sam2`` package
    (``configs/sam2.1/sam2.1_hiera_{t,s,b+,l}.yaml``) or a path to a YAML file of the same layout."""
    device: str = "auto"
    """Torch device: ``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    bfloat16_on_cuda: bool = True
    """Run under bfloat16 autocast on CUDA, as SAM 2's own examples do (ignored on the CPU)."""
    mask_threshold: float = 0.0
    """A pixel belongs to an object where SAM 2's mask logit exceeds this (0 = probability 0.5)."""
    fill_hole_area_px: int = 8
    """SAM 2's hole filling in the low-resolution masks, pixels (its default; needs SAM 2's compiled
    extension, without which it is skipped and the meta says so)."""
    cross_negatives: bool = True
    """Give the tools' jaw keypoints to the object as negative clicks (the jaws overlap the object)."""
    jpeg_quality: int = 95
    """Quality of the temporary JPEG frames SAM 2's ``init_state`` reads."""
    roi_margin_px: int = 16
    """Margin added around object and tools for ``roi``, pixels."""

    def __post_init__(self) -> None:
        if not self.model_cfg:
            raise ConfigError("masks: sam2 model_cfg must name a SAM 2 config (e.g. "
                              "configs/sam2.1/sam2.1_hiera_l.yaml) or a YAML file, got ''")
        check_device_name("masks", self.device)
        if self.roi_margin_px < 0 or self.fill_hole_area_px < 0:
            raise ConfigError("masks: sam2 roi_margin_px and fill_hole_area_px must be >= 0, got "
                              f"{self.roi_margin_px!r}, {self.fill_hole_area_px!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"masks: sam2 jpeg_quality must be in 1..100, got {self.jpeg_quality!r}")


def resolve_model_cfg(model_cfg: str) -> Path:
    """The model config file: ``model_cfg`` itself when it is a file, else that path inside the installed
    ``sam2`` package; refused with the available names otherwise."""
    p = Path(model_cfg).expanduser()
    if p.is_file():
        return p
    import sam2

    root = Path(sam2.__file__).parent
    q = root / model_cfg
    if q.is_file():
        return q
    names = sorted(str(x.relative_to(root)) for x in root.glob("configs/**/*.yaml"))
    raise PluginUnavailableError(
        f"masks.model_cfg = {model_cfg!r} is neither a YAML file nor a config of the installed sam2 package "
        f"(it has {', '.join(names) or 'none'}); set masks.model_cfg to the config of the checkpoint")


def sam2_has_extension() -> bool:
    """Whether SAM 2's compiled extension (``sam2._C``, used for hole filling) is importable."""
    try:
        import sam2._C  # noqa: F401
    except ImportError:
        return False
    return True


_PREDICTORS: dict[tuple[str, int, int, str, str, int], Any] = {}


def build_video_predictor(cfg_file: Path, ckpt: Path, device: str, fill_hole_area_px: int) -> Any:
    """A ``SAM2VideoPredictor`` from a config file and a checkpoint, in eval mode on ``device``.

    The overrides are those of ``sam2.build_sam.build_sam2_video_predictor`` (video predictor class,
    dynamic multimask fallback, binarised click masks for the memory encoder, hole filling). Cached per
    process by (checkpoint, size, mtime, device, config, hole area): an extraction loads it once.
    """
    st = ckpt.stat()
    key = (str(ckpt.resolve()), st.st_size, st.st_mtime_ns, device, str(cfg_file.resolve()), fill_hole_area_px)
    if key in _PREDICTORS:
        return _PREDICTORS[key]
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    try:
        conf = OmegaConf.load(cfg_file)
    except Exception as e:  # noqa: BLE001 - yaml and omegaconf raise several types
        raise PluginUnavailableError(f"masks: {cfg_file} is not a readable YAML config ({e}); "
                                     "set masks.model_cfg to a SAM 2 config") from None
    if "model" not in conf or "_target_" not in conf.model:
        raise PluginUnavailableError(f"masks: {cfg_file} has no 'model._target_': it is not a SAM 2 model config; "
                                     "set masks.model_cfg to one (configs/sam2.1/sam2.1_hiera_l.yaml)")
    conf.model._target_ = "sam2.sam2_video_predictor.SAM2VideoPredictor"
    OmegaConf.update(conf, "model.sam_mask_decoder_extra_args", {
        "dynamic_multimask_via_stability": True,
        "dynamic_multimask_stability_delta": 0.05,
        "dynamic_multimask_stability_thresh": 0.98,
    }, merge=True, force_add=True)
    OmegaConf.update(conf, "model.binarize_mask_from_pts_for_mem_enc", True, force_add=True)
    OmegaConf.update(conf, "model.fill_hole_area", int(fill_hole_area_px), force_add=True)
    OmegaConf.resolve(conf)
    try:
        model = instantiate(conf.model, _recursive_=True)
    except Exception as e:  # noqa: BLE001 - hydra wraps the model's own errors
        raise PluginUnavailableError(f"masks: the model of {cfg_file} cannot be built ({e}); check the config "
                                     "against the installed sam2 version") from None
    state = load_state_dict(ckpt, "masks")
    load_into(model, state, ckpt, "masks", f"SAM 2 model of {cfg_file.name}", field="model_cfg")
    model = model.to(device).eval()
    _PREDICTORS.clear()  # one model at a time: a large SAM 2 is ~1 GB
    _PREDICTORS[key] = model
    return model


def masks_from_logits(obj_ids: Sequence[int], logits: np.ndarray, threshold: float,
                      num_tools: int) -> tuple[np.ndarray, np.ndarray]:
    """flowkit's masks from one frame of SAM 2's output.

    ``obj_ids``: SAM 2's object ids (1 = the object, ``2 + i`` = tool ``i``); ``logits`` (n, H, W) or
    (n, 1, H, W). Returns ``object_mask`` (H, W) bool, the object's pixels that no tool claims, and
    ``tool_bits`` (H, W) uint8, bit ``i`` where tool ``i``'s logit exceeds ``threshold``.
    """
    logits = np.asarray(logits)
    if logits.ndim == 4:
        logits = logits[:, 0]
    h, w = logits.shape[1:]
    obj = np.zeros((h, w), dtype=bool)
    bits = np.zeros((h, w), dtype=np.uint8)
    for k, oid in enumerate(obj_ids):
        m = logits[k] > threshold
        if oid == 1:
            obj = m
        elif 2 <= oid < 2 + num_tools:
            bits[m] |= np.uint8(1 << (oid - 2))
    return obj & (bits == 0), bits


@register_stage
class MasksSam2(FrameStage):
    """``masks: sam2``: object id 1 = the object, ids 2.. = the tools, prompted on frame 0."""

    name = "masks"
    impl = "sam2"
    version = "2"  # 2: built from the config file, cross negatives, masks_from_logits
    config_cls = MasksSam2Config
    inputs = ("frames", "prompts")
    outputs = ("object_mask", "tool_mask", "roi")
    causal = False  # needs the whole clip before its first output: offline only (flowkit.etl.online)

    def external_files(self, ctx: Any) -> list[Path]:
        """The checkpoint, the config file and SAM 2's code (module docstring): their content keys the cache."""
        files = checkpoint_files(self.config.checkpoint)
        try:
            import sam2
        except ImportError:
            return files  # process_frames refuses with the fix
        try:
            files.append(resolve_model_cfg(self.config.model_cfg))
        except PluginUnavailableError:
            pass  # process_frames refuses with the config names
        root = Path(sam2.__file__).parent
        files.append(root / "sam2_video_predictor.py")
        files += sorted(root.glob("_C*.so"))
        return files

    def check_available(self) -> tuple[Path, Path, str]:
        """(checkpoint, config file, torch device), or :class:`PluginUnavailableError` with the fix."""
        try:
            import sam2  # noqa: F401
        except ImportError:
            raise PluginUnavailableError(
                "masks: sam2 needs the 'sam2' package, which is not installed; `make install` installs it "
                "(or SAM2_BUILD_CUDA=0 pip install sam2), or use masks: classical") from None
        ckpt = checkpoint_path("masks", "sam2", self.config.checkpoint, WEIGHTS_HELP,
                               alternative="masks: classical")
        return ckpt, resolve_model_cfg(self.config.model_cfg), resolve_device(self.config.device, "masks")

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Same outputs as ``masks: classical``; refuses with :class:`PluginUnavailableError` up front."""
        prompts, prompt_warnings = rectified_prompts_and_warnings(ctx, self.name)
        if len(prompts.tools) > _MAX_TOOLS:
            raise StageError(f"masks: sam2 handles at most {_MAX_TOOLS} tools (tool_mask is 8 bits), the prompts "
                             f"name {len(prompts.tools)}", episode=ctx.episode, stage=self.name)
        ckpt, cfg_file, device = self.check_available()
        return self._run(ctx, prompts, frames, ckpt, cfg_file, device, warnings=list(prompt_warnings))

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Warnings (object lost, prompts clipped) and meta (device, seconds per frame) of the run."""
        return {}, StageOutput(warnings=list(getattr(self, "_warnings", [])), meta=dict(getattr(self, "_meta", {})))

    def _run(self, ctx: Any, prompts: Any, frames: Iterator[Arrays], ckpt: Path, cfg_file: Path,
             device: str, warnings: list[str] | None = None) -> Iterator[Arrays]:
        import torch

        cfg = self.config
        self._warnings: list[str] = list(warnings or [])
        self._meta: dict[str, Any] = {}
        hole = cfg.fill_hole_area_px if sam2_has_extension() else 0
        tmp = Path(tempfile.mkdtemp(prefix=f"flowkit-sam2-{ctx.episode}-"))
        try:
            n, shape = 0, None
            for t, item in enumerate(frames):  # SAM 2's init_state reads a folder of JPEG frames named by index
                rgb = np.asarray(item["left"])
                shape = rgb.shape[:2]
                cv2.imwrite(str(tmp / f"{t:05d}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                n += 1
            if n == 0:
                return
            t0 = time.perf_counter()
            predictor = build_video_predictor(cfg_file, ckpt, device, hole)
            load_s = time.perf_counter() - t0
            autocast = (torch.autocast("cuda", dtype=torch.bfloat16)
                        if device.startswith("cuda") and cfg.bfloat16_on_cuda else contextlib.nullcontext())
            results: dict[int, tuple[np.ndarray, np.ndarray]] = {}
            t1 = time.perf_counter()
            with torch.inference_mode(), autocast, _quiet_tqdm():
                state = predictor.init_state(video_path=str(tmp), offload_video_to_cpu=True)
                self._add_prompts(predictor, state, prompts)
                for frame_idx, obj_ids, mask_logits in predictor.propagate_in_video(state):
                    logits = mask_logits.float().cpu().numpy()
                    results[int(frame_idx)] = masks_from_logits(list(obj_ids), logits, cfg.mask_threshold,
                                                                len(prompts.tools))
            run_s = time.perf_counter() - t1
            self._meta = {"device": device, "model_cfg": str(cfg_file), "checkpoint": str(ckpt),
                          "load_s": round(load_s, 3), "ms_per_frame": round(1000.0 * run_s / n, 2),
                          "hole_filling": bool(hole)}
            if hole == 0 and cfg.fill_hole_area_px > 0:
                self._meta["hole_filling_note"] = "sam2 has no compiled extension (sam2._C): hole filling skipped"
            if not results.get(0, (np.zeros(1, bool), None))[0].any():
                raise StageError(
                    "SAM 2 returns an empty object mask at frame 0 for the object prompt; move the prompt onto "
                    "the object (or check masks.checkpoint and masks.model_cfg belong together)",
                    episode=ctx.episode, stage=self.name)
            empty_from = None
            for t in range(n):
                obj, bits = results[t]
                if shape is not None and obj.shape != shape:
                    raise StageError(f"SAM 2 returned {obj.shape} masks for {shape} frames", episode=ctx.episode,
                                     stage=self.name)
                if not obj.any() and empty_from is None:
                    empty_from = t
                elif obj.any():
                    empty_from = None
                box = _bbox(obj | (bits > 0), cfg.roi_margin_px, obj.shape) or (0, 0, obj.shape[1], obj.shape[0])
                yield {"object_mask": obj.astype(np.uint8), "tool_mask": bits, "roi": np.asarray(box, np.int32)}
            if empty_from is not None:
                self._warnings.append(
                    f"episode {ctx.episode}: the object mask is empty from frame {empty_from} on (SAM 2 lost the "
                    "object or it left the view); check the prompts")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _add_prompts(self, predictor: Any, state: Any, prompts: Any) -> None:
        """Frame-0 clicks: object id 1 (positive, negative, box, tool keypoints as negatives), tools 2.."""
        pts = prompts.object.points_array().reshape(-1, 2)
        neg = [prompts.object.negative_array().reshape(-1, 2)]
        if self.config.cross_negatives:
            neg += [tool.keypoints() for tool in prompts.tools]
        negs = np.concatenate(neg) if neg else np.zeros((0, 2))
        points = np.concatenate([pts, negs]).astype(np.float32)
        labels = np.concatenate([np.ones(len(pts)), np.zeros(len(negs))]).astype(np.int32)
        box = None if prompts.object.box is None else np.asarray(prompts.object.box, dtype=np.float32)
        predictor.add_new_points_or_box(state, frame_idx=0, obj_id=1, points=points, labels=labels, box=box)
        for i, tool in enumerate(prompts.tools):
            kp = tool.keypoints().astype(np.float32)
            predictor.add_new_points_or_box(state, frame_idx=0, obj_id=2 + i, points=kp,
                                            labels=np.ones(len(kp), dtype=np.int32))


@contextlib.contextmanager
def _quiet_tqdm() -> Iterator[None]:
    """SAM 2 prints tqdm bars for frame loading and propagation; flowkit has its own progress bar, so the
    two modules' ``tqdm`` are silenced while the stage runs (and restored after)."""
    import importlib

    from tqdm import tqdm

    mods = [importlib.import_module(m) for m in ("sam2.sam2_video_predictor", "sam2.utils.misc")]
    saved = [(m, m.tqdm) for m in mods if hasattr(m, "tqdm")]
    for m, _ in saved:
        m.tqdm = functools.partial(tqdm, disable=True)
    try:
        yield
    finally:
        for m, orig in saved:
            m.tqdm = orig
