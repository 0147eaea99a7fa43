"""Small synthetic stereo fixtures for tests/io: 64x48 frames whose brightness encodes the frame index."""

from __future__ import annotations

import numpy as np

from flowkit.calib.ros import CameraInfoFields

W, H = 64, 48


def make_frames(n: int, *, side: str = "left", width: int = W, height: int = H) -> list[np.ndarray]:
    """``n`` (H, W, 3) uint8 RGB frames; frame k has base level 20 + 28 k, right frames are shifted by 9.

    A bright vertical bar at a side-dependent column lets tests check that SBS halves are not swapped.
    """
    frames = []
    for k in range(n):
        img = np.zeros((height, width, 3), np.uint8)
        img[:] = (20 + 28 * k + (9 if side == "right" else 0)) % 256
        img[:, :, 1] = 60  # green constant: channel order must survive (RGB, not BGR)
        col = 8 if side == "left" else width - 16
        img[:, col : col + 8, 0] = 250
        frames.append(img)
    return frames


def frame_level(img: np.ndarray) -> float:
    """Mean of the blue channel away from the bar: 20 + 28 k (+9 right), robust to lossy coding."""
    return float(img[4:-4, 20:-20, 2].mean())


def mean_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def make_camera_info(
    side: str, *, width: int = W, height: int = H, baseline_m: float = 0.005
) -> CameraInfoFields:
    fx = 50.0 if side == "left" else 51.0
    K = np.array([[fx, 0, width / 2], [0, fx, height / 2], [0, 0, 1]], dtype=np.float64)
    P = np.hstack([K, np.zeros((3, 1))])
    if side == "right":
        P[0, 3] = -fx * baseline_m
    return CameraInfoFields(
        width=width,
        height=height,
        K=K,
        D=np.array([0.1, -0.01, 0.001, 0.0, 0.0]),
        R=np.eye(3),
        P=P,
        distortion_model="plumb_bob",
        frame_id=f"cam_{side}",
    )
