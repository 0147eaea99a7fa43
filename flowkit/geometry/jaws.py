"""Per-frame detection of a surgical tool's two jaw tips from its silhouette (left rectified image).

The jaws are thin and move fast when they open or close, so frame-to-frame point tracking loses them
within a few frames. Their silhouette is easy to find instead: each branch is a straight bar hinged at the
jaw base (pivot), so its tip is the point of the branch *farthest from the base*. Given the base pixel,
the distal direction (base -> tips, from the previous frame) and the projected jaw length, the detector

1. removes the tool's body (clevis, shaft) by a morphological opening with a disk of radius
   ``body_radius_frac * length_px``, wider than a jaw branch but narrower than the body, so that only
   thin protrusions remain (those reaching at least ``min_reach_frac * length_px`` out of the body and,
   with ``attached_only``, touching it: ``exclude`` can cut a grasped needle's far end off the body);
   of these it keeps the pixels whose distance ``r`` from the base lies in
   ``[min_frac, max_frac] * length_px`` (the clevis around the pivot is closer, a grasped object or the
   shaft farther) and whose angle to the distal direction is at most ``half_angle_deg``;
2. takes the farthest pixel as the first tip (averaging the pixels within ``tip_band_px`` of that
   distance and within ``split_deg / 2`` of its angle, for sub-pixel stability);
3. looks for a second branch among the pixels at least ``split_deg`` away in angle from the first tip and
   at least ``second_frac`` of its distance: when found, it is the second tip (the jaw is open); when not,
   both tips coincide (closed jaws project onto one bar).

All positions are ``(u, v)`` pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, kw_only=True)
class JawDetectorParams:
    """Geometry of the search, relative to the projected jaw length (see the module docstring)."""

    body_radius_frac: float = 0.13
    min_reach_frac: float = 0.25
    min_frac: float = 0.4
    max_frac: float = 1.2
    half_angle_deg: float = 100.0
    split_deg: float = 14.0
    second_frac: float = 0.6
    tip_band_px: float = 1.5
    min_pixels: int = 3
    attached_only: bool = True


@dataclass(frozen=True)
class JawDetection:
    """One frame's detection: ``tips_uv`` (2, 2) pixels (equal when closed), ``open`` whether two branches
    were found, ``distal_dir`` (2,) unit vector base -> tips midpoint."""

    tips_uv: np.ndarray
    open: bool
    distal_dir: np.ndarray
    bar_axis: np.ndarray | None = None
    """Closed jaws only: (2, 2) a point (u, v) of the bar and its unit direction, the principal axis of the
    branch's pixels when they are elongated (eigenvalue ratio >= 4); None otherwise."""


def detect_jaw_tips(
    jaw_mask: np.ndarray,
    base_uv: np.ndarray,
    distal_dir: np.ndarray,
    *,
    length_px: float,
    exclude: np.ndarray | None = None,
    params: JawDetectorParams = JawDetectorParams(),
) -> JawDetection | None:
    """The two jaw tips of one tool in one frame, or None when no branch is found.

    Args:
        jaw_mask: (H, W) bool, pixels of this tool (its jaws, clevis, possibly shaft).
        base_uv: (2,) jaw base (pivot) pixel.
        distal_dir: (2,) direction from the base towards the tips (any length > 0), e.g. from the
            previous frame's tips.
        length_px: projected length of one jaw branch when parallel to the image plane, pixels.
        exclude: (H, W) bool or None, pixels that are never a tip (e.g. around the grasped object); they
            still count as body.
        params: search geometry.

    Returns:
        :class:`JawDetection`, tips sorted so that tip 0 is on the counter-clockwise side of the distal
        direction (image axes, v down) when the jaw is open.
    """
    base = np.asarray(base_uv, dtype=np.float64)
    d = np.asarray(distal_dir, dtype=np.float64)
    nd = float(np.hypot(d[0], d[1]))
    if not (np.all(np.isfinite(base)) and np.isfinite(nd) and nd > 0 and length_px > 0):
        return None
    d = d / nd
    h, w = jaw_mask.shape
    R = params.max_frac * length_px
    u0, u1 = int(max(np.floor(base[0] - R), 0)), int(min(np.ceil(base[0] + R) + 1, w))
    v0, v1 = int(max(np.floor(base[1] - R), 0)), int(min(np.ceil(base[1] + R) + 1, h))
    if u0 >= u1 or v0 >= v1:
        return None
    crop = np.ascontiguousarray(jaw_mask[v0:v1, u0:u1]).astype(np.uint8)
    rb = max(1, int(round(params.body_radius_frac * length_px)))
    body = cv2.morphologyEx(crop, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rb + 1,) * 2))
    body = cv2.dilate(body, np.ones((3, 3), np.uint8))
    thin = (crop > 0) & (body == 0)
    if exclude is not None:
        thin &= ~np.asarray(exclude[v0:v1, u0:u1], dtype=bool)
    thin = thin.astype(np.uint8)
    # A branch sticks out of the body by a good part of its length; slivers along the body's outline
    # left by the opening do not. A branch also grows out of the body: a piece cut off from it by
    # excluded pixels (the far end of a grasped needle beyond its object mask) is not one.
    reach = cv2.distanceTransform((body == 0).astype(np.uint8), cv2.DIST_L2, 3)
    n_cc, labels = cv2.connectedComponents(thin, connectivity=8)
    if n_cc > 1:
        best = np.zeros(n_cc)
        np.maximum.at(best, labels.ravel(), reach.ravel())
        ok_cc = best >= params.min_reach_frac * length_px
        if params.attached_only:
            touching = cv2.dilate(body, np.ones((3, 3), np.uint8)) > 0
            attached = np.zeros(n_cc, dtype=bool)
            attached[np.unique(labels[touching & (thin > 0)])] = True
            ok_cc &= attached
        ok_cc[0] = False
        thin = ok_cc[labels].astype(np.uint8)
    vs, us = np.nonzero(thin)
    if us.size < params.min_pixels:
        return None
    rel = np.stack([us + u0 - base[0], vs + v0 - base[1]], axis=1)
    r = np.hypot(rel[:, 0], rel[:, 1])
    along = rel @ d
    across = rel[:, 0] * d[1] - rel[:, 1] * d[0]  # > 0: counter-clockwise side of d (v down)
    phi = np.degrees(np.arctan2(across, along))
    keep = (r >= params.min_frac * length_px) & (r <= R) & (np.abs(phi) <= params.half_angle_deg)
    if int(keep.sum()) < params.min_pixels:
        return None
    rel, r, phi = rel[keep], r[keep], phi[keep]
    tip1, phi1, r1 = _tip(rel, r, phi, int(np.argmax(r)), params)
    far = (np.abs(phi - phi1) >= params.split_deg) & (r >= params.second_frac * r1)
    if int(far.sum()) >= params.min_pixels:
        idx = np.flatnonzero(far)
        tip2, phi2, _ = _tip(rel, r, phi, int(idx[np.argmax(r[idx])]), params)
        tips = np.stack([tip1, tip2]) if phi1 >= phi2 else np.stack([tip2, tip1])
        is_open = True
    else:
        tips = np.stack([tip1, tip1])
        is_open = False
    mid = tips.mean(axis=0)
    n = float(np.hypot(mid[0], mid[1]))
    axis = None if is_open else _bar_axis(rel, base)
    return JawDetection(tips_uv=tips + base, open=is_open, distal_dir=mid / n if n > 0 else d, bar_axis=axis)


def _bar_axis(rel: np.ndarray, base: np.ndarray) -> np.ndarray | None:
    """Principal axis (point, unit direction) of one bar's pixels ``rel`` (relative to ``base``), or None
    when they are too few or not elongated enough for a direction."""
    if rel.shape[0] < 10:
        return None
    c = rel.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((rel - c).T))
    if not w[1] >= 4.0 * max(w[0], 1e-9):
        return None
    return np.stack([c + base, v[:, 1]])


def _tip(rel: np.ndarray, r: np.ndarray, phi: np.ndarray, k: int, params: JawDetectorParams) -> tuple[np.ndarray, float, float]:
    """Average of the pixels near the farthest pixel ``k`` of one branch: (tip rel. to base, angle, distance)."""
    sel = (r >= r[k] - params.tip_band_px) & (np.abs(phi - phi[k]) <= 0.5 * params.split_deg)
    return rel[sel].mean(axis=0), float(phi[sel].mean()), float(r[k])


def project_onto_line(p: np.ndarray, p0: np.ndarray, u: np.ndarray, *, max_shift: float) -> np.ndarray:
    """``p`` (2,) moved onto the line through ``p0`` with unit direction ``u``, or unchanged when that
    would move it farther than ``max_shift`` (pixels)."""
    rel = np.asarray(p, dtype=np.float64) - p0
    shift = rel - (rel @ u) * u
    return p - shift if float(np.hypot(shift[0], shift[1])) <= max_shift else np.asarray(p, dtype=np.float64)


def assign_tips(tips_uv: np.ndarray, prev_uv: np.ndarray) -> np.ndarray:
    """``tips_uv`` (2, 2) reordered to best match ``prev_uv`` (2, 2) (identity when prev is NaN)."""
    if not np.all(np.isfinite(prev_uv)):
        return tips_uv
    keep = np.linalg.norm(tips_uv - prev_uv, axis=1).sum()
    swap = np.linalg.norm(tips_uv[::-1] - prev_uv, axis=1).sum()
    return tips_uv[::-1].copy() if swap < keep else tips_uv


def point_on_ray_at_distance(ray: np.ndarray, center: np.ndarray, distance: float, z_ref: float) -> np.ndarray:
    """The point of the camera ray ``z * ray`` at ``distance`` from ``center``, camera frame, metres.

    A jaw branch is a rigid bar of known length hinged at its base, so once the base is in 3D and the tip
    is seen at some pixel, the tip's depth follows from geometry instead of from the (thin, unreliable)
    depth at the tip pixel: ``|z ray - center| = distance`` has up to two solutions (the tip in front of or
    behind the base); the one whose depth is nearer ``z_ref`` (a rough measured depth) is returned. When the
    ray passes farther than ``distance`` from ``center`` (the pixel lies beyond the bar's reach), the ray's
    closest point to ``center`` is moved onto the sphere: the result is always at ``distance`` from
    ``center``.

    Args:
        ray: (3,) ray direction with ``ray[2] == 1`` (``K^-1 (u, v, 1)``).
        center: (3,) the hinge (jaw base), camera frame, metres.
        distance: bar length, metres (> 0).
        z_ref: depth used to choose between the two solutions, metres; NaN picks the one nearer the base.

    Returns:
        (3,) point, camera frame, metres.
    """
    r = np.asarray(ray, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    a = float(r @ r)
    b = float(r @ c)
    disc = b * b - a * (float(c @ c) - distance * distance)
    if disc < 0:
        p = (b / a) * r  # closest point of the ray to the centre, then onto the sphere
        d = p - c
        return c + d * (distance / max(float(np.linalg.norm(d)), 1e-12))
    roots = np.array([(b - np.sqrt(disc)) / a, (b + np.sqrt(disc)) / a])
    ref = z_ref if np.isfinite(z_ref) else c[2]
    return roots[int(np.argmin(np.abs(roots - ref)))] * r
