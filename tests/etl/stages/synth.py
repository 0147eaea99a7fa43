"""Small synthetic builders for the extraction-stage tests: a 96x72 rig, a pink blob and a grey tool."""

from __future__ import annotations

import numpy as np

from flowkit.calib.rectify import compute_rectification
from flowkit.calib.stereo import StereoCalibration
from flowkit.etl.context import EpisodeContext
from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt

W, H = 96, 72
FX = 80.0
BASELINE_M = 0.005


def make_ctx(
    num_frames: int, *, prompts: Prompts | None = None, T_world_cam: np.ndarray | None = None, episode: str = "ep0"
) -> EpisodeContext:
    """An undistorted side-by-side rig (rectification is the identity) of W x H pixels."""
    K = np.array([[FX, 0.0, (W - 1) / 2], [0.0, FX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    kwargs = {} if T_world_cam is None else {"T_world_cam": T_world_cam}
    calib = StereoCalibration(
        K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), image_size=(W, H), R=np.eye(3), T=[-BASELINE_M, 0, 0], **kwargs
    )
    rect = compute_rectification(calib)
    return EpisodeContext(
        episode=episode,
        num_frames=num_frames,
        fps=30.0,
        image_size=(W, H),
        calibration=calib,
        rect=rect,
        prompts=prompts,
    )


def texture(h: int, w: int, seed: int, scale: float = 1.0) -> np.ndarray:
    """Smooth random texture in [-1, 1], (h, w) float32, trackable by LK."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((h, w)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 1.5 * scale)
    return tex / (np.abs(tex).max() + 1e-9)


def scene(
    t: int,
    *,
    blob_center=(40.0, 36.0),
    blob_axes=(20.0, 14.0),
    blob_velocity=(0.0, 0.0),
    tool_x0: float = 70.0,
    tool_velocity: float = 0.0,
    tool_width: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``t`` of a synthetic scene: RGB (H, W, 3) uint8, object truth (H, W) bool, tool truth (H, W) bool.

    Dark olive textured background; a pink/red textured ellipse (the tissue) moving with
    ``blob_velocity`` px/frame; a vertical grey bar (the tool shaft, from the top edge down to v = 50) whose
    left edge is at ``tool_x0 + tool_velocity * t``, drawn over the blob.
    """
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    bg_tex = texture(H, W, 1)
    img = np.empty((H, W, 3), np.float32)
    img[..., 0] = 70 + 15 * bg_tex
    img[..., 1] = 80 + 15 * bg_tex
    img[..., 2] = 30 + 10 * bg_tex
    cu = blob_center[0] + blob_velocity[0] * t
    cv_ = blob_center[1] + blob_velocity[1] * t
    obj = ((uu - cu) / blob_axes[0]) ** 2 + ((vv - cv_) / blob_axes[1]) ** 2 <= 1.0
    # Texture moves with the blob: sample a larger texture shifted by the blob's motion.
    big = texture(H + 40, W + 40, 2)
    import cv2

    M = np.float32([[1, 0, 20 - blob_velocity[0] * t], [0, 1, 20 - blob_velocity[1] * t]])
    tex = cv2.warpAffine(big, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    img[obj, 0] = (200 + 40 * tex)[obj]
    img[obj, 1] = (90 + 40 * tex)[obj]
    img[obj, 2] = (110 + 40 * tex)[obj]
    x0 = tool_x0 + tool_velocity * t
    tool = (uu >= x0) & (uu < x0 + tool_width) & (vv <= 50)
    shade = 150 + 20 * texture(H, W, 3)
    for c in range(3):
        img[tool, c] = shade[tool]
    return np.clip(img, 0, 255).astype(np.uint8), obj, tool


def default_prompts(tool_x: float = 74.0) -> Prompts:
    """Prompts (raw = rectified here) on the default scene: two clicks in the blob, a tool at tool_x."""
    return Prompts(
        object=ObjectPrompt(points=((40.0, 36.0), (30.0, 30.0)), box=(18.0, 20.0, 62.0, 52.0)),
        tools=(ToolPrompt(name="psm1", jaw_tips=((tool_x - 2, 48.0), (tool_x + 2, 48.0)), jaw_base=(tool_x, 40.0)),),
        source="prompts.json",
        episode="ep0",
    )
