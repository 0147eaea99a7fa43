"""Procedural stereo recordings with exactly known disparity.

A textured slanted plane seen by a rectified stereo pair: the left image is a moving vessel-like
texture; the right image is the left warped by the known disparity field ``d(u, v) = d0 + du * u + dv * v``
so that ``right(u - d(u, v), v) = left(u, v)``. With zero distortion and identity R, rectification is the
identity and the ground-truth depth is ``fx * baseline / d``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass(frozen=True, kw_only=True)
class SyntheticStereoSpec:
    """Geometry of a synthetic recording; lengths in metres, pixels where named ``_px``."""

    width: int = 96
    height: int = 72
    num_frames: int = 6
    fps: float = 10.0
    fx_px: float = 80.0
    baseline_m: float = 0.005
    disparity_px: float = 8.0
    """Disparity at the image centre."""
    slope_u: float = 0.02
    """Disparity change per pixel along u."""
    slope_v: float = 0.0
    shift_px_per_frame: float = 1.5
    """Texture motion in the left image per frame (pixels along u)."""
    seed: int = 0


def vessel_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """(h, w, 3) uint8 RGB pinkish texture with dark vessel-like curves and fine noise (good for matching)."""
    rng = np.random.default_rng(seed)
    base = np.zeros((h, w, 3), np.float32)
    base[..., 0], base[..., 1], base[..., 2] = 200, 120, 120
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.2)
    noise2 = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 4.0)
    img = base + (30 * noise / (noise.std() + 1e-6))[..., None] + (25 * noise2 / (noise2.std() + 1e-6))[..., None]
    vessels = np.zeros((h, w), np.uint8)
    for _ in range(max(3, (h * w) // 2000)):
        pts = np.cumsum(rng.normal(0, max(2.0, w / 30), (12, 2)), axis=0) + rng.uniform([0, 0], [w, h])
        cv2.polylines(vessels, [pts.astype(np.int32)], False, 255, thickness=int(rng.integers(1, 3)))
    img[vessels > 0] *= np.array([0.55, 0.35, 0.4], np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def disparity_field(spec: SyntheticStereoSpec) -> np.ndarray:
    """(H, W) float32 ground-truth disparity, pixels, of the left image."""
    u, v = np.meshgrid(np.arange(spec.width, dtype=np.float32), np.arange(spec.height, dtype=np.float32))
    return (spec.disparity_px + spec.slope_u * (u - spec.width / 2) + spec.slope_v * (v - spec.height / 2)).astype(np.float32)


def render_frames(spec: SyntheticStereoSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (left, right) RGB uint8 pairs of the recording."""
    pad = int(spec.num_frames * abs(spec.shift_px_per_frame)) + 64
    tex = vessel_texture(spec.height + 8, spec.width + 2 * pad, spec.seed)
    d = disparity_field(spec)
    u, v = np.meshgrid(np.arange(spec.width, dtype=np.float32), np.arange(spec.height, dtype=np.float32))
    out = []
    for t in range(spec.num_frames):
        off = pad + t * spec.shift_px_per_frame
        left = cv2.remap(tex, (u + off).astype(np.float32), v + 4, cv2.INTER_LINEAR)
        # right(x, v) = left(x + d_at(x), v); d at the right pixel is approximated by a fixed-point iteration.
        dx = d.copy()
        for _ in range(4):
            dx = cv2.remap(d, (u + dx).astype(np.float32), v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        right = cv2.remap(tex, (u + dx + off).astype(np.float32), v + 4, cv2.INTER_LINEAR)
        out.append((left, right))
    return out


def calibration_dict(spec: SyntheticStereoSpec) -> dict:
    """flowkit calibration JSON of the synthetic rig (zero distortion, identity R, baseline along -x)."""
    K = [[spec.fx_px, 0.0, spec.width / 2], [0.0, spec.fx_px, spec.height / 2], [0.0, 0.0, 1.0]]
    return {
        "format": "flowkit.stereo_calibration", "version": 1,
        "image_size": [spec.width, spec.height],
        "left": {"K": K, "D": [0.0, 0.0, 0.0, 0.0, 0.0]},
        "right": {"K": K, "D": [0.0, 0.0, 0.0, 0.0, 0.0]},
        "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "T_m": [-spec.baseline_m, 0.0, 0.0],
    }


def write_frame_dir_episode(root: Path, spec: SyntheticStereoSpec) -> Path:
    """Write ``root/left/*.png``, ``root/right/*.png`` and ``root/calibration.json``; returns ``root``."""
    root = Path(root)
    (root / "left").mkdir(parents=True, exist_ok=True)
    (root / "right").mkdir(parents=True, exist_ok=True)
    for t, (l, r) in enumerate(render_frames(spec)):
        cv2.imwrite(str(root / "left" / f"frame_{t:04d}.png"), cv2.cvtColor(l, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "right" / f"frame_{t:04d}.png"), cv2.cvtColor(r, cv2.COLOR_RGB2BGR))
    (root / "calibration.json").write_text(json.dumps(calibration_dict(spec), indent=1))
    (root / "fps.txt").write_text(f"{spec.fps}\n")
    return root
