"""Stereo rectification: the rectified camera pair, its remap tables, and disparity -> depth / 3D.

The rectified left camera frame ("rect") is the left camera rotated by ``R1`` (``x_rect = R1 @ x_left``)
so that both rectified images share ``K_rect`` and epipolar lines are image rows. A point at depth
``Z`` metres then appears in the right rectified image ``d = fx * B / Z`` pixels to the left of where
it appears in the left one (``CALIB_ZERO_DISPARITY``: both principal points coincide).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from flowkit.calib.stereo import StereoCalibration, calibration_error
from flowkit.errors import InputError

#: How many rectifications (with their remap tables, ~8 MB per 1280x1024 eye) stay memoised.
RECTIFICATION_CACHE_SIZE = 4


@dataclass(frozen=True, kw_only=True, eq=False)
class Rectification:
    """A rectified stereo pair, from :func:`compute_rectification`. Arrays are read-only."""

    K_rect: np.ndarray
    """(3, 3) intrinsics shared by the rectified left and right cameras, pixels."""
    baseline_m: float
    """Distance between the rectified optical centres along the rectified x axis, metres, positive."""
    Q: np.ndarray
    """(4, 4) disparity-to-depth matrix of ``cv2.stereoRectify``: ``[X Y Z W]^T = Q @ [u v d 1]^T``."""
    R1: np.ndarray
    """(3, 3) rotation from the left camera frame to the rectified left frame."""
    R2: np.ndarray
    """(3, 3) rotation from the right camera frame to the rectified right frame."""
    P1: np.ndarray
    """(3, 4) projection of the rectified left camera, ``[K_rect | 0]``."""
    P2: np.ndarray
    """(3, 4) projection of the rectified right camera, ``[K_rect | (-fx * baseline_m, 0, 0)^T]``."""
    image_size: tuple[int, int]
    """(width, height) of the rectified images (same as the raw ones), pixels."""
    T_world_rect: np.ndarray
    """(4, 4) pose of the rectified left camera in the world: ``T_world_cam @ [[R1^T, 0], [0, 1]]``."""
    map_left: tuple[np.ndarray, np.ndarray]
    """``cv2.initUndistortRectifyMap`` of the left eye, CV_16SC2 fixed point: (H, W, 2) int16, (H, W) uint16."""
    map_right: tuple[np.ndarray, np.ndarray]
    """Same for the right eye."""
    alpha: float = 0.0
    """Free scaling parameter given to ``cv2.stereoRectify`` (0: only valid pixels, 1: all raw pixels)."""
    source: str = "<memory>"
    """Calibration file this rectification came from; named in error messages."""

    @property
    def fx_px(self) -> float:
        """Rectified focal length, pixels."""
        return float(self.K_rect[0, 0])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistort and rectify one raw stereo frame.

        ``left``, ``right``: (H, W) or (H, W, C) raw images of ``image_size``, any dtype ``cv2.remap``
        takes. Returns the rectified (H, W[, C]) images (``INTER_LINEAR``, black outside the raw image).
        """
        for what, img in (("left image", left), ("right image", right)):
            img = np.asarray(img)
            if img.ndim not in (2, 3):
                raise InputError(f"{what} has shape {img.shape}; expected (H, W) or (H, W, C)")
            h, w = img.shape[:2]
            if (w, h) != self.image_size:
                cw, ch = self.image_size
                raise calibration_error(
                    self.source,
                    "image_size",
                    f"{what} is {w}x{h} but calibration says {cw}x{ch}",
                    "recalibrate or pass the calibration that matches this recording",
                )
        if self.is_identity:  # an ideal rig (e.g. the simulator's): remapping would copy every pixel as is
            return np.array(left, copy=True), np.array(right, copy=True)
        out_l = cv2.remap(np.asarray(left), *self.map_left, interpolation=cv2.INTER_LINEAR)
        out_r = cv2.remap(np.asarray(right), *self.map_right, interpolation=cv2.INTER_LINEAR)
        return out_l, out_r

    @functools.cached_property
    def is_identity(self) -> bool:
        """True when both remap tables map every pixel onto itself (no distortion, no rotation, same
        intrinsics, to the tables' 1/32-pixel resolution), so :meth:`rectify` can skip ``cv2.remap``."""
        w, h = self.image_size
        grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1)
        return all(
            xy.shape == grid.shape and np.array_equal(xy, grid) and not np.any(frac)
            for xy, frac in (self.map_left, self.map_right)
        )

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Depth along the rectified optical axis, ``depth_m = fx * baseline_m / d``.

        ``disparity_px``: any shape, left-image disparity in pixels (``u_left - u_right``). Returns the
        same shape, float32 for float32/float16 input else float64, NaN where ``d <= 0`` or NaN.
        """
        d = np.asarray(disparity_px)
        dtype = np.float32 if d.dtype in (np.float32, np.float16) else np.float64
        d = d.astype(dtype, copy=False)
        valid = np.isfinite(d) & (d > 0)
        depth = np.full(d.shape, np.nan, dtype=dtype)
        np.divide(dtype(self.fx_px * self.baseline_m), d, out=depth, where=valid)
        return depth

    def points_from_disparity(self, disparity_px: np.ndarray, *, uv: np.ndarray | None = None) -> np.ndarray:
        """Back-project disparities to 3D points in the rectified left camera frame, metres.

        Without ``uv``: ``disparity_px`` is a dense (H, W) map over the left rectified image and the
        result is (H, W, 3). With ``uv``: (..., 2) subpixel (u, v) locations in the left rectified image
        and ``disparity_px`` (...) their disparities; the result is (..., 3). Frame: x right, y down,
        z forward. NaN where the disparity is invalid (``<= 0`` or NaN). Same as ``Q`` applied to
        ``(u, v, d, 1)``.
        """
        d = np.asarray(disparity_px)
        z = self.depth_from_disparity(d)
        dtype = z.dtype
        if uv is None:
            if d.ndim != 2:
                raise InputError(
                    f"disparity_px has shape {d.shape}; a dense disparity map must be (H, W) "
                    "(pass uv= for sparse points)"
                )
            h, w = d.shape
            v, u = np.mgrid[0:h, 0:w].astype(dtype)
        else:
            uv = np.asarray(uv)
            if uv.shape[-1:] != (2,) or uv.shape[:-1] != d.shape:
                raise InputError(
                    f"uv has shape {uv.shape} and disparity_px {d.shape}; expected uv (..., 2) "
                    "with disparity_px (...)"
                )
            u = uv[..., 0].astype(dtype)
            v = uv[..., 1].astype(dtype)
        K = self.K_rect
        x = (u - dtype.type(K[0, 2])) * z / dtype.type(K[0, 0])
        y = (v - dtype.type(K[1, 2])) * z / dtype.type(K[1, 1])
        return np.stack([x, y, z], axis=-1)

    def to_dict(self) -> dict:
        """The small matrices (no remap tables) as JSON-serialisable lists, for manifests."""
        return {
            "image_size": list(self.image_size),
            "alpha": self.alpha,
            "K_rect": self.K_rect.tolist(),
            "baseline_m": self.baseline_m,
            "Q": self.Q.tolist(),
            "R1": self.R1.tolist(),
            "R2": self.R2.tolist(),
            "P1": self.P1.tolist(),
            "P2": self.P2.tolist(),
            "T_world_rect": self.T_world_rect.tolist(),
        }


_cache: OrderedDict[tuple[str, float], Rectification] = OrderedDict()
_cache_lock = threading.Lock()


def compute_rectification(calib: StereoCalibration, *, alpha: float = 0.0) -> Rectification:
    """Rectify ``calib`` with ``cv2.stereoRectify(..., CALIB_ZERO_DISPARITY, alpha)`` and build the maps.

    Memoised (small LRU keyed by ``calib.fingerprint()`` and ``alpha``), so calling it per episode is
    cheap. Raises ``CalibrationError`` for a vertical rig or a pair whose eyes look swapped.
    """
    alpha = float(alpha)
    if not (alpha == -1.0 or 0.0 <= alpha <= 1.0):
        raise calibration_error(
            calib.source, "alpha", f"alpha is {alpha}", "alpha must be in [0, 1] (or -1 for OpenCV's default)"
        )
    key = (calib.fingerprint(), alpha)
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
    if hit is not None:
        return hit if hit.source == calib.source else dataclasses.replace(hit, source=calib.source)
    rect = _compute(calib, alpha)
    with _cache_lock:
        _cache[key] = rect
        _cache.move_to_end(key)
        while len(_cache) > RECTIFICATION_CACHE_SIZE:
            _cache.popitem(last=False)
    return rect


def clear_rectification_cache() -> None:
    """Forget memoised rectifications (frees their remap tables)."""
    with _cache_lock:
        _cache.clear()


def _compute(calib: StereoCalibration, alpha: float) -> Rectification:
    size = calib.image_size
    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(
        calib.K1,
        calib.D1,
        calib.K2,
        calib.D2,
        size,
        calib.R,
        calib.T,
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=alpha,
    )
    fx = float(P2[0, 0])
    tx_px, ty_px = float(P2[0, 3]), float(P2[1, 3])
    if abs(ty_px) > abs(tx_px):
        raise calibration_error(
            calib.source,
            "T",
            f"the rig is vertical (T = {calib.T.tolist()} m is mostly along y)",
            "flowkit supports side-by-side stereo only; check that R, T are left-to-right",
        )
    baseline_m = -tx_px / fx
    if baseline_m <= 0:
        raise calibration_error(
            calib.source,
            "T",
            f"the right camera is to the left of the left camera (T[0] = {calib.T[0]:g} m > 0)",
            "left and right look swapped: swap the videos, or give R, T as left-to-right "
            "(x_right = R @ x_left + T)",
        )
    T_cam_rect = np.eye(4)
    T_cam_rect[:3, :3] = R1.T
    T_world_rect = calib.T_world_cam @ T_cam_rect
    map_left = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, size, cv2.CV_16SC2)
    map_right = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, size, cv2.CV_16SC2)
    arrays = [R1, R2, P1, P2, Q, T_world_rect, *map_left, *map_right]
    for a in arrays:
        a.flags.writeable = False
    K_rect = np.ascontiguousarray(P1[:, :3])
    K_rect.flags.writeable = False
    return Rectification(
        K_rect=K_rect,
        baseline_m=baseline_m,
        Q=Q,
        R1=R1,
        R2=R2,
        P1=P1,
        P2=P2,
        image_size=size,
        T_world_rect=T_world_rect,
        map_left=tuple(map_left),
        map_right=tuple(map_right),
        alpha=alpha,
        source=calib.source,
    )
