"""Synthetic stereo rigs with known geometry, built in code (no fixture files)."""

from __future__ import annotations

import cv2
import numpy as np

from flowkit.calib import StereoCalibration

WIDTH, HEIGHT = 320, 240


def make_rig(*, source: str = "rig.yaml", distortion: bool = True, **overrides) -> StereoCalibration:
    """A 320x240 rig: 4.5 mm baseline, ~1.3 deg relative rotation, mild radial/tangential distortion."""
    R, _ = cv2.Rodrigues(np.array([0.010, -0.020, 0.005]))
    values = {
        "K1": np.array([[300.0, 0.0, 158.3], [0.0, 302.0, 121.7], [0.0, 0.0, 1.0]]),
        "D1": np.array([-0.12, 0.03, 0.0008, -0.0005, 0.0]) if distortion else np.zeros(5),
        "K2": np.array([[305.0, 0.0, 162.1], [0.0, 304.0, 118.4], [0.0, 0.0, 1.0]]),
        "D2": np.array([-0.09, 0.015, -0.0006, 0.0004, 0.0]) if distortion else np.zeros(5),
        "image_size": (WIDTH, HEIGHT),
        "R": R,
        "T": np.array([-0.0045, 0.0002, -0.0001]),
        "source": source,
    }
    values.update(overrides)
    return StereoCalibration(**values)


def ideal_rig(
    *, f: float = 500.0, baseline_m: float = 0.005, source: str = "ideal.yaml"
) -> StereoCalibration:
    """Two identical pinhole cameras, no distortion, parallel axes, right eye ``baseline_m`` to the right."""
    K = np.array([[f, 0.0, 159.5], [0.0, f, 119.5], [0.0, 0.0, 1.0]])
    return StereoCalibration(
        K1=K,
        D1=np.zeros(5),
        K2=K,
        D2=np.zeros(5),
        image_size=(WIDTH, HEIGHT),
        R=np.eye(3),
        T=np.array([-baseline_m, 0.0, 0.0]),
        source=source,
    )


def scene_points(n: int = 40, seed: int = 0) -> np.ndarray:
    """(n, 3) points in the left camera frame, metres, 4-15 cm deep, inside both fields of view."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.04, 0.15, n)
    x = rng.uniform(-0.3, 0.3, n) * z
    y = rng.uniform(-0.25, 0.25, n) * z
    return np.stack([x, y, z], axis=1)


def project(calib: StereoCalibration, X_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw (distorted) pixel projections (n, 2) of left-frame points into the left and right cameras."""
    uv_l, _ = cv2.projectPoints(X_left, np.zeros(3), np.zeros(3), calib.K1, calib.D1)
    rvec, _ = cv2.Rodrigues(calib.R)
    uv_r, _ = cv2.projectPoints(X_left, rvec, calib.T, calib.K2, calib.D2)
    return uv_l.reshape(-1, 2), uv_r.reshape(-1, 2)


def full_frame_rig(*, source: str = "full.yaml") -> StereoCalibration:
    """A 1280x1024 rig calibrated on the full sensor (dVRK-like: fx ~ 1228 px, 4.1 mm baseline), with
    distortion and a small relative rotation; videos made from it are crops and/or resizes."""
    R, _ = cv2.Rodrigues(np.array([0.004, -0.008, 0.002]))
    return StereoCalibration(
        K1=np.array([[1228.0, 0.0, 633.4], [0.0, 1230.5, 519.8], [0.0, 0.0, 1.0]]),
        D1=np.array([-0.21, 0.11, 0.0006, -0.0004, 0.0]),
        K2=np.array([[1231.2, 0.0, 648.9], [0.0, 1233.0, 507.1], [0.0, 0.0, 1.0]]),
        D2=np.array([-0.19, 0.09, -0.0005, 0.0003, 0.0]),
        image_size=(1280, 1024),
        R=R,
        T=np.array([-0.0041, 0.00005, -0.00002]),
        source=source,
    )
