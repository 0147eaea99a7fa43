"""Sub-pixel sampling of single-channel images that contain invalid (NaN) pixels.

Pixel centres are at integer coordinates (OpenCV convention): ``image[v, u]`` is the value at
``(u, v)``, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
"""

from __future__ import annotations

import numpy as np


def bilinear_sample(image: np.ndarray, uv: np.ndarray, *, min_weight: float = 1e-6) -> np.ndarray:
    """Bilinear interpolation of ``image`` at sub-pixel locations, ignoring invalid neighbours.

    Of the four pixels around ``(u, v)`` only the finite ones contribute; their bilinear weights are
    renormalised to sum to 1. So one NaN neighbour (e.g. a disparity hole) does not invalidate a sample,
    but a sample whose valid neighbours carry less than ``min_weight`` of the bilinear weight is NaN.

    Args:
        image: (H, W) float map (e.g. ``disparity_px``), NaN where invalid.
        uv: (..., 2) float (u, v) pixel coordinates; NaN entries give NaN.

    Returns:
        (...) float64 sampled values; NaN outside the image (beyond the outermost pixel centres), at NaN
        ``uv``, or where no valid neighbour contributes.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {img.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape[-1:] != (2,):
        raise ValueError(f"uv must be (..., 2), got shape {uv.shape}")
    h, w = img.shape
    u = uv[..., 0]
    v = uv[..., 1]
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uc = np.where(inside, u, 0.0)
    vc = np.where(inside, v, 0.0)
    u0 = np.clip(np.floor(uc).astype(np.int64), 0, max(w - 2, 0))
    v0 = np.clip(np.floor(vc).astype(np.int64), 0, max(h - 2, 0))
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    fu = uc - u0
    fv = vc - v0
    total = np.zeros(u.shape)
    acc = np.zeros(u.shape)
    for uu, vv, wgt in (
        (u0, v0, (1 - fu) * (1 - fv)),
        (u1, v0, fu * (1 - fv)),
        (u0, v1, (1 - fu) * fv),
        (u1, v1, fu * fv),
    ):
        val = img[vv, uu]
        ok = np.isfinite(val)
        acc += np.where(ok, val, 0.0) * np.where(ok, wgt, 0.0)
        total += np.where(ok, wgt, 0.0)
    out = np.full(u.shape, np.nan)
    good = inside & (total > min_weight)
    out[good] = acc[good] / total[good]
    return out


def window_median(image: np.ndarray, uv: np.ndarray, *, radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Median of the finite pixels of the ``(2r+1) x (2r+1)`` window centred on the pixel nearest ``uv``.

    Args:
        image: (H, W) float map, NaN where invalid.
        uv: (..., 2) float (u, v) pixel coordinates.
        radius_px: window half-size r, pixels (0: the nearest pixel alone).

    Returns:
        ``(median, valid_fraction)``, each (...) float64: the median (NaN where no pixel of the window is
        valid or ``uv`` is NaN/outside the image) and the fraction of the window's in-image pixels that are
        finite (0 where ``uv`` is invalid).
    """
    img = np.asarray(image, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    h, w = img.shape
    r = int(radius_px)
    shape = uv.shape[:-1]
    flat = uv.reshape(-1, 2)
    med = np.full(flat.shape[0], np.nan)
    frac = np.zeros(flat.shape[0])
    ok = np.all(np.isfinite(flat), axis=1)
    ui = np.where(ok, np.rint(np.where(ok, flat[:, 0], 0)), -1).astype(np.int64)
    vi = np.where(ok, np.rint(np.where(ok, flat[:, 1], 0)), -1).astype(np.int64)
    ok &= (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    if np.any(ok):
        # Pad with NaN so every window has the same size; padded pixels do not count as "in image".
        padded = np.pad(img, r, mode="constant", constant_values=np.nan)
        inimg = np.pad(np.ones_like(img, dtype=bool), r, mode="constant", constant_values=False)
        du, dv = np.meshgrid(np.arange(2 * r + 1), np.arange(2 * r + 1))
        idx = np.flatnonzero(ok)
        rows = vi[idx, None] + dv.reshape(1, -1)
        cols = ui[idx, None] + du.reshape(1, -1)
        win = padded[rows, cols]
        n_in = inimg[rows, cols].sum(axis=1)
        n_ok = np.isfinite(win).sum(axis=1)
        frac[idx] = n_ok / np.maximum(n_in, 1)
        has = n_ok > 0
        if np.any(has):
            med[idx[has]] = np.nanmedian(win[has], axis=1)
    return med.reshape(shape), frac.reshape(shape)
