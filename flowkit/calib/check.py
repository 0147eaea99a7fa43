"""Checks of a stereo calibration against the images it is used on.

A calibration that does not fit the recording (another rig, another resolution, swapped eyes, a moved
camera) still rectifies and triangulates, silently wrong. These checks match features between the two
rectified images and measure what rectification promises:

* matches lie on the same row: the **vertical residual** ``|y_left - y_right|`` (pixels) is ~0;
* the right eye sees a point further left: disparities ``x_left - x_right`` are positive (most of them
  negative means the eyes are **swapped**);
* the relative pose of the rectified pair, estimated from the matches alone with pycolmap's essential
  matrix (LO-RANSAC), is a pure translation along -x: its **rotation** (degrees) and the angle between
  its translation direction and -x (degrees) are ~0.

Used by the ``stereo_check`` stage (``--pipeline stereo``) and by the disparity stage's range check.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_MATCHES = 12
"""Fewer good matches than this and a pair is not checked (too little texture to say anything)."""
POSE_MIN_MATCHES = 50
"""Fewer good matches than this and the relative pose is not estimated (a few matches on a near-planar
surface give a confident but wrong pose: 12-19 matches on a simulated frame gave 0.6 deg of rotation)."""
POSE_MATCHES = 400
"""The relative pose is estimated from at most this many matches (a fixed-seed subset): more add time, not
accuracy, to a five-parameter fit."""


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else np.ascontiguousarray(img)


def match_features(left: np.ndarray, right: np.ndarray, *, max_features: int = 1000,
                   ratio: float = 0.75, contrast_threshold: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches between two images (RGB or grey uint8), mutual nearest neighbours passing Lowe's ratio test.

    ``contrast_threshold`` is SIFT's (OpenCV default 0.04), lowered because smooth tissue has little contrast:
    on a simulated 640x480 frame 0.04 found 14 raw matches, 0.005 found 239 good ones; textured images
    keep their ``max_features`` strongest either way.

    Returns ``(pts_left, pts_right)``: (N, 2) float64 pixel coordinates (x, y) of the matched keypoints.
    """
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)
    kl, dl = sift.detectAndCompute(_grey(left), None)
    kr, dr = sift.detectAndCompute(_grey(right), None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(dl, dr, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(dr, dl)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in fwd if len(p) == 2)
             if m.distance < ratio * n.distance and back.get(m.trainIdx) == m.queryIdx]
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 2))
    il, ir = np.array(pairs).T
    pl = np.array([kl[i].pt for i in il], np.float64)
    pr = np.array([kr[i].pt for i in ir], np.float64)
    return pl, pr


def epipolar_inliers(pts_left: np.ndarray, pts_right: np.ndarray, *, threshold_px: float = 1.5) -> np.ndarray:
    """(N,) bool: matches consistent with one fundamental matrix (OpenCV's RANSAC), i.e. not mismatches.

    The fundamental matrix is estimated freely (not assuming rectification), so a rig whose rows are off
    keeps its matches and the vertical residual measures the offset instead of discarding it.
    """
    n = len(pts_left)
    if n < 8:
        return np.ones(n, bool)
    _, mask = cv2.findFundamentalMat(pts_left, pts_right, cv2.FM_RANSAC, threshold_px, 0.999)
    return np.ones(n, bool) if mask is None else mask.ravel().astype(bool)


def good_matches(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`match_features` kept to the :func:`epipolar_inliers`: ``(pts_left, pts_right)``, (N, 2) pixels."""
    pl, pr = match_features(left, right)
    keep = epipolar_inliers(pl, pr)
    return pl[keep], pr[keep]


def relative_pose_errors_deg(pts_left: np.ndarray, pts_right: np.ndarray, K: np.ndarray,
                             image_size: tuple[int, int]) -> tuple[float, float, int]:
    """Rotation angle of the estimated right-from-left pose and the angle of its translation from -x, degrees.

    The pose comes from pycolmap's essential-matrix estimation (LO-RANSAC, cheirality) on matches of a
    rectified pair with intrinsics ``K`` (both eyes share ``K_rect``), on at most :data:`POSE_MATCHES` of
    them; a correct rectified rig gives (0, 0). Returns ``(rotation_deg, translation_direction_deg, inliers)``;
    NaNs with fewer than :data:`POSE_MIN_MATCHES` matches or when it cannot be estimated.
    """
    import pycolmap

    if len(pts_left) < POSE_MIN_MATCHES:
        return float("nan"), float("nan"), 0
    if len(pts_left) > POSE_MATCHES:
        pick = np.sort(np.random.default_rng(0).choice(len(pts_left), POSE_MATCHES, replace=False))
        pts_left, pts_right = pts_left[pick], pts_right[pick]
    w, h = (int(v) for v in image_size)
    cam = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                          params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])])
    opts = pycolmap.RANSACOptions()
    opts.max_error = 1.0
    opts.random_seed = 0
    res = pycolmap.estimate_essential_matrix(np.ascontiguousarray(pts_left), np.ascontiguousarray(pts_right),
                                             cam, cam, opts)
    if not res:
        return float("nan"), float("nan"), 0
    pose = res["cam2_from_cam1"]
    R = np.asarray(pose.rotation.matrix())
    t = np.asarray(pose.translation, float)
    rot_deg = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    tn = np.linalg.norm(t)
    dir_deg = float(np.degrees(np.arccos(np.clip(-t[0] / tn, -1, 1)))) if tn > 0 else float("nan")
    inliers = int(np.count_nonzero(res.get("inlier_mask", np.ones(len(pts_left), bool))))
    return rot_deg, dir_deg, inliers


@dataclass(frozen=True)
class PairCheck:
    """What one rectified pair says about its calibration (pixels and degrees)."""

    matches: int
    """Good feature matches (mutual, ratio test, epipolar RANSAC inliers)."""
    vertical_residual_px_median: float
    vertical_residual_px_p95: float
    disparity_px_p5: float
    disparity_px_median: float
    disparity_px_p95: float
    negative_disparity_fraction: float
    """Share of matches with x_left < x_right: most of them negative means swapped eyes."""
    rotation_error_deg: float
    translation_direction_error_deg: float


def check_rectified_pair(left: np.ndarray, right: np.ndarray, K_rect: np.ndarray, *,
                         pose: bool = True) -> PairCheck | None:
    """Match a rectified pair and measure rows, disparities and (optionally) the relative pose.

    Returns None when the pair has fewer than :data:`MIN_MATCHES` good matches.
    """
    pl, pr = good_matches(left, right)
    if len(pl) < MIN_MATCHES:
        return None
    dy = np.abs(pl[:, 1] - pr[:, 1])
    dx = pl[:, 0] - pr[:, 0]
    rot, tdir = float("nan"), float("nan")
    if pose:
        h, w = left.shape[:2]
        rot, tdir, _ = relative_pose_errors_deg(pl, pr, K_rect, (w, h))
    return PairCheck(
        matches=len(pl),
        vertical_residual_px_median=float(np.median(dy)), vertical_residual_px_p95=float(np.percentile(dy, 95)),
        disparity_px_p5=float(np.percentile(dx, 5)), disparity_px_median=float(np.median(dx)),
        disparity_px_p95=float(np.percentile(dx, 95)),
        negative_disparity_fraction=float(np.mean(dx < 0)),
        rotation_error_deg=rot, translation_direction_error_deg=tdir,
    )


def row_aligned_disparities(left: np.ndarray, right: np.ndarray, *, max_row_px: float = 1.5) -> np.ndarray:
    """Disparities (pixels) of the feature matches of a rectified pair that lie on the same row (sparse)."""
    pl, pr = good_matches(left, right)
    on_row = np.abs(pl[:, 1] - pr[:, 1]) <= max_row_px
    return (pl[on_row, 0] - pr[on_row, 0]).astype(np.float64)
