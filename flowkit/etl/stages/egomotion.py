"""``egomotion``: the endoscope's own motion, so a moving camera does not become object flow (optional stage).

flowkit's object frame is fixed at frame 0 in the camera (paper Sec. III-A: ``T_world_obj`` from the initial
point cloud ``^wP_0``). Without this stage every point of frame ``t`` is lifted with the frame-0 pose
``rect.T_world_rect``, so a panning endoscope moves the whole scene, object included. With it in the
pipeline (``pipelines/moving_camera.yaml``), ``lift3d``, ``tools`` and ``pointclouds`` lift frame ``t`` with
``T_world_rect @ T_cam0_camt``: everything is expressed in the frame-0 rectified left camera.

``egomotion: pnp`` estimates the motion from the static background of the rectified left image:

1. Background: pixels outside the object and tool masks (``masks.object_mask``, every ``masks.tool_mask``
   bit), dilated by ``mask_margin_px``, with valid depth that is locally smooth (the depth range of the
   3x3 window within ``depth_edge_mm``: no depth edges, where a pixel's depth is a mix of two surfaces).
2. A keyframe holds Shi-Tomasi corners of its background and their 3D positions from ``depth.depth_m``,
   moved into the frame-0 camera with the keyframe's own pose. Frame 0 is the first keyframe.
3. Frame ``t``: the keyframe's corners are tracked straight from the keyframe's image into frame ``t``
   (pyramidal Lucas-Kanade, started at their projection with the previous frame's pose, forward-backward
   checked), then ``cv2.solvePnPRansac`` (stereo depth gives the metric scale) and Levenberg-Marquardt
   refinements on the inliers, from RANSAC's pose and from the previous frame's (kept unless it explains
   clearly fewer points: :func:`pose_from_points`), give ``T_camt_cam0``, hence ``T_cam0_camt``. With
   ``use_depth_at_t`` the pose is refined on frame ``t``'s disparity too (:func:`refine_with_depth`).
4. Frame 0 is tried first on every frame (no drift while the view overlaps it). When it gives fewer than
   ``min_inliers`` inliers or less than ``min_inlier_fraction`` of its corners, the current keyframe is
   tried, and then the last valid frame becomes a new keyframe. Because a keyframe's 3D points are already
   in the frame-0 camera, PnP against it chains the poses (``T_cam0_camk @ T_camk_camt``) without a second
   step; its error adds the keyframe's error.
5. Corners tracked more than ``MOVER_GATE`` x ``reprojection_px`` from where an accepted pose puts them are
   movers (an instrument shaft the tool mask missed) and are not used again: a moving group cannot grow
   into a rival consensus.
6. A frame where no reference gives ``min_inliers`` inliers is invalid (``valid`` False) and keeps the
   previous frame's pose; the stage warns with the count.

``egomotion: recorded`` reads a recorded pose stream instead (:func:`read_camera_poses_csv`), a
``camera_poses.csv`` next to the recording (docs/extraction.md, "Moving endoscopes").

Online (:mod:`flowkit.etl.online`, ``flowkit deploy --perception online``): ``egomotion: pnp`` is causal. It
is a FrameStage whose generator holds the keyframes, the movers and the previous pose, and frame ``t``'s pose
uses frames ``<= t`` only (no global refinement or smoothing), so the episode runner and the online driver
run the same generator and give the same numbers (tests/etl/test_online_egomotion.py). ``egomotion:
recorded`` is offline only: its CSV lies beside a recording, which a live stream does not have
(:meth:`EgomotionRecorded.online_problem`); the online driver refuses a pipeline with it.

Outputs per frame:

- ``T_cam0_camt_m``: (T, 4, 4) float64, translation in metres: the rectified left camera at ``t`` in the
  rectified left camera at frame 0 (``x_cam0 = T_cam0_camt_m[t] @ x_camt``); identity at frame 0.
- ``num_inliers``: (T,) int32, PnP inliers (the reference's corners at frame 0; 0 where invalid or recorded).
- ``valid``: (T,) bool, the pose was estimated (or recorded) at this frame.
- ``reference_frame``: (T,) int32, the keyframe the pose was estimated against (-1 where invalid).
"""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flowkit.errors import ConfigError, InputError, StageError
from flowkit.etl.registry import register_stage
from flowkit.etl.stage import Arrays, EpisodeStage, FrameStage, StageConfig, StageOutput

CAMERA_POSES_NAME = "camera_poses.csv"
"""The recorded pose stream next to a recording, read by ``egomotion: recorded``."""
OUTPUTS = ("T_cam0_camt_m", "num_inliers", "valid", "reference_frame")


# ------------------------------------------------------------------------------------------ geometry


@dataclass(frozen=True)
class PoseEstimate:
    """One PnP solution: ``T_cam0_camt`` (4, 4) float64 (metres) and ``inliers`` (N,) bool over the input points."""

    T_cam0_camt: np.ndarray
    inliers: np.ndarray

    @property
    def num_inliers(self) -> int:
        """How many of the points agree with the pose."""
        return int(self.inliers.sum())


def pose_from_points(
    points_cam0_m: np.ndarray, uv_px: np.ndarray, K: np.ndarray, *, reprojection_px: float = 2.0,
    iterations: int = 200, guess_T_cam0_camt: np.ndarray | None = None, seed: int = 0,
) -> PoseEstimate | None:
    """The camera pose at ``t`` from 3D points in the frame-0 camera and where they are seen at ``t``.

    ``points_cam0_m``: (N, 3) metres, frame-0 camera; ``uv_px``: (N, 2) pixels in the frame-``t`` image of
    the camera with intrinsics ``K`` (3, 3), no distortion (rectified). RANSAC PnP (EPnP minimal solver,
    ``reprojection_px`` inlier threshold) then Levenberg-Marquardt refinements on the inliers; with
    ``guess_T_cam0_camt`` (the previous frame's pose) the inliers are refined from it too, and that
    solution is kept unless it has under ``GUESS_INLIER_SHARE`` of the other's inliers. Returns None
    with fewer than 6 points or when RANSAC finds no pose.
    """
    X = np.ascontiguousarray(points_cam0_m, dtype=np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if len(X) < 6:
        return None
    K = np.asarray(K, dtype=np.float64)
    cv2.setRNGSeed(int(seed))  # RANSAC's sampling: the same inputs give the same pose
    ok, rvec, tvec, idx = cv2.solvePnPRansac(
        X, uv, K, None, iterationsCount=int(iterations), reprojectionError=float(reprojection_px),
        confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or idx is None or len(idx) < 4:
        return None
    inl = np.zeros(len(X), dtype=bool)
    inl[idx.ravel()] = True
    best = _refine(X, uv, K, rvec, tvec, inl, reprojection_px)
    if guess_T_cam0_camt is not None:
        # The camera moves smoothly: RANSAC's inliers refined from the previous frame's pose are preferred
        # unless they explain clearly fewer points (it is stale after lost frames).
        G = invert_pose(guess_T_cam0_camt)
        start = _refine(X, uv, K, cv2.Rodrigues(G[:3, :3])[0], G[:3, 3].reshape(3, 1), inl, reprojection_px)
        if start[2].sum() >= GUESS_INLIER_SHARE * best[2].sum():
            best = start
    rvec, tvec, inl = best
    T_camt_cam0 = np.eye(4)
    T_camt_cam0[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_camt_cam0[:3, 3] = tvec.ravel()
    return PoseEstimate(T_cam0_camt=invert_pose(T_camt_cam0), inliers=inl)


MOVER_GATE = 3.0
"""A corner tracked more than this many ``reprojection_px`` from where an accepted pose puts it is a mover."""
GUESS_INLIER_SHARE = 0.9
"""The pose refined from the previous frame's is kept when it has at least this share of the inliers of the
one refined from RANSAC's (:func:`pose_from_points`)."""


def _refine(X, uv, K, rvec, tvec, inl, reprojection_px) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two Levenberg-Marquardt refinements on the inliers (re-selected after each) from ``(rvec, tvec)``."""
    rvec, tvec = np.asarray(rvec, np.float64).reshape(3, 1).copy(), np.asarray(tvec, np.float64).reshape(3, 1).copy()
    for _ in range(2):
        if inl.sum() < 6:
            break
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
        inl = _reprojection_error(X, uv, K, rvec, tvec) <= reprojection_px
    return rvec, tvec, inl


DISPARITY_NOISE_PX = 0.25
"""Assumed standard deviation of a stereo disparity, pixels (SGBM's sub-pixel interpolation), in
:func:`refine_with_depth`."""
TRACK_NOISE_PX = 0.5
"""Assumed standard deviation of a tracked corner, pixels, in :func:`refine_with_depth`."""


def refine_with_depth(points_cam0_m: np.ndarray, uv_px: np.ndarray, depth_t_m: np.ndarray, K: np.ndarray,
                      baseline_m: float, T_cam0_camt: np.ndarray) -> tuple[np.ndarray, float]:
    """Refine ``T_cam0_camt`` (4, 4) with the frame-``t`` stereo depth as well as the image positions.

    PnP alone leaves a valley on a near-planar scene through a narrow lens: a pan by ``theta`` and a sideways
    shift by ``z theta`` move the image alike, and RANSAC landed 4.6 deg / 15 mm off on a 0.6 deg frame of
    the simulator. The depth at ``t`` tells them apart (the pan tilts the surface's depth across the image).
    Minimises, robustly (soft-L1), the reprojection residuals over ``TRACK_NOISE_PX`` plus the disparity
    residuals ``fx B (1 / z_pred - 1 / z_t)`` over ``DISPARITY_NOISE_PX``, where ``z_t`` is ``depth_t_m``
    (H, W) at the rounded ``uv_px`` (N, 2) (points without a finite depth there keep only the reprojection).
    ``points_cam0_m`` (N, 3): the inliers' 3D positions in the frame-0 camera. Returns the refined pose and
    its robust cost (to compare starts).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    X = np.asarray(points_cam0_m, dtype=np.float64)
    uv = np.asarray(uv_px, dtype=np.float64)
    h, w = depth_t_m.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    z_t = np.asarray(depth_t_m, dtype=np.float64)[vi, ui]
    has_z = np.isfinite(z_t) & (z_t > 0)
    fB = float(K[0, 0]) * float(baseline_m)
    T0 = invert_pose(T_cam0_camt)  # camt <- cam0

    def residuals(x: np.ndarray) -> np.ndarray:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        p = X @ R.T + x[3:]
        z = np.maximum(p[:, 2], 1e-6)
        proj = (p @ K.T)[:, :2] / z[:, None]
        r_uv = ((proj - uv) / TRACK_NOISE_PX).ravel()
        r_d = (fB / z[has_z] - fB / z_t[has_z]) / DISPARITY_NOISE_PX
        return np.concatenate([r_uv, r_d])

    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3]])
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=2.0, method="trf", max_nfev=50)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    T[:3, 3] = sol.x[3:]
    return invert_pose(T), float(sol.cost)


def _reprojection_error(X: np.ndarray, uv: np.ndarray, K: np.ndarray, rvec, tvec) -> np.ndarray:
    proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    return np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def project(points_cam0_m: np.ndarray, T_cam0_camt: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) frame-0 camera points -> (N, 2) pixels in the frame-``t`` image and (N,) depth there, metres."""
    T = invert_pose(T_cam0_camt)
    x = np.asarray(points_cam0_m, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = x @ np.asarray(K, dtype=np.float64).T
        return uvw[:, :2] / uvw[:, 2:3], x[:, 2]


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error, degrees; translation error, millimetres) between two (4, 4) poses."""
    dR = np.asarray(T_est)[:3, :3].T @ np.asarray(T_true)[:3, :3]
    angle = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
    return angle, float(1000.0 * np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_true)[:3, 3]))


def background_mask(object_mask: np.ndarray, tool_mask: np.ndarray | None, depth_m: np.ndarray, *,
                    margin_px: int, depth_edge_mm: float) -> np.ndarray:
    """(H, W) bool: static background usable for ego-motion (module docstring, step 1)."""
    moving = np.asarray(object_mask) > 0
    if tool_mask is not None:
        moving |= np.asarray(tool_mask) > 0
    if margin_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1,) * 2)
        moving = cv2.dilate(moving.astype(np.uint8), k) > 0
    z = np.asarray(depth_m, dtype=np.float32)
    finite = np.isfinite(z) & (z > 0)
    zf = np.where(finite, z, 0.0).astype(np.float32)
    k3 = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(zf, k3)
    zmin = cv2.erode(np.where(finite, z, np.inf).astype(np.float32), k3)
    smooth = (zmax - zmin) <= depth_edge_mm * 1e-3
    return ~moving & finite & smooth


# ------------------------------------------------------------------------------------------ egomotion: pnp


@dataclass(frozen=True, kw_only=True)
class EgomotionPnpConfig(StageConfig):
    """Camera motion from background corners tracked against keyframes and RANSAC PnP on stereo depth."""

    max_features: int = 400
    """Most corners per keyframe (Shi-Tomasi, on the background only)."""
    feature_quality: float = 0.005
    """``cv2.goodFeaturesToTrack`` quality level (relative to the strongest corner); tissue is low-contrast."""
    min_distance_px: float = 6.0
    """Smallest distance between two corners, pixels."""
    mask_margin_px: int = 5
    """Object and tool masks are dilated by this before choosing background corners, pixels."""
    depth_edge_mm: float = 3.0
    """A corner's 3x3 depth window must span at most this, millimetres (no depth edges)."""
    win_size_px: int = 21
    """Lucas-Kanade window side, pixels (odd)."""
    pyramid_levels: int = 3
    """Lucas-Kanade pyramid levels above the image."""
    fb_max_px: float = 1.0
    """Largest forward-backward error of a tracked corner, pixels."""
    reprojection_px: float = 1.5
    """RANSAC PnP inlier threshold, pixels."""
    ransac_iterations: int = 300
    """RANSAC PnP iterations."""
    min_inliers: int = 15
    """A pose needs at least this many PnP inliers; fewer leaves the frame invalid."""
    min_inlier_fraction: float = 0.3
    """Below this fraction of the reference's corners as inliers, a keyframe closer in time is tried."""
    use_depth_at_t: bool = True
    """Refine each pose with frame t's stereo depth too (:func:`refine_with_depth`), not the image alone."""

    # Window and spacing scale with the image; the error thresholds (a tracker's sub-pixel noise) do not.
    pixel_fields = ("min_distance_px", "mask_margin_px", "win_size_px")

    def __post_init__(self) -> None:
        for name, least in (("max_features", 6), ("min_inliers", 6), ("ransac_iterations", 1)):
            if getattr(self, name) < least:
                raise ConfigError(f"EgomotionPnpConfig.{name} = {getattr(self, name)!r}; give an integer >= {least} "
                                  "(PnP needs at least 6 points)")
        for name in ("feature_quality", "min_distance_px", "depth_edge_mm", "fb_max_px", "reprojection_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"EgomotionPnpConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.mask_margin_px < 0:
            raise ConfigError(f"EgomotionPnpConfig.mask_margin_px must be >= 0, got {self.mask_margin_px!r}")
        if self.win_size_px < 3 or self.win_size_px % 2 == 0:
            raise ConfigError(f"EgomotionPnpConfig.win_size_px must be odd and >= 3, got {self.win_size_px!r}")
        if not 0 <= self.pyramid_levels <= 8:
            raise ConfigError(f"EgomotionPnpConfig.pyramid_levels must be in [0, 8], got {self.pyramid_levels!r}")
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise ConfigError(f"EgomotionPnpConfig.min_inlier_fraction must be in [0, 1], got {self.min_inlier_fraction!r}")


@dataclass
class _Keyframe:
    frame: int
    gray: np.ndarray
    uv_px: np.ndarray  # (N, 2) float32 corners in the keyframe image
    points_cam0_m: np.ndarray  # (N, 3) their 3D positions in the frame-0 camera
    moving: np.ndarray | None = None  # (N,) bool: corners seen to move against an accepted pose, never used again
    tracked: tuple[np.ndarray, np.ndarray] | None = None  # the last frame's (uv (N, 2), ok (N,)) from _estimate

    def forget_movers(self, T_cam0_camt: np.ndarray, K: np.ndarray, gate_px: float) -> None:
        """Mark the corners last tracked farther than ``gate_px`` from their projection under an accepted pose:
        on an instrument shaft the tool mask missed, on a moving tissue flap. They stay out of later frames,
        so such a group cannot grow into a rival consensus as it moves away."""
        if self.tracked is None:
            return
        uv, ok = self.tracked
        proj, _ = project(self.points_cam0_m, T_cam0_camt, K)
        far = ok & (np.linalg.norm(proj - uv, axis=1) > gate_px)
        self.moving = far if self.moving is None else self.moving | far


@dataclass
class _Frame:
    t: int
    gray: np.ndarray
    background: np.ndarray
    depth_m: np.ndarray
    T_cam0_camt: np.ndarray


@register_stage
class EgomotionPnp(FrameStage):
    """``egomotion: pnp``: ``T_cam0_camt`` per frame from the static background (module docstring)."""

    name = "egomotion"
    impl = "pnp"
    version = "1"
    config_cls = EgomotionPnpConfig
    inputs = ("frames", "masks", "depth")
    outputs = OUTPUTS

    def process_frames(self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]) -> Iterator[Arrays]:
        """Yield ``T_cam0_camt_m`` (4, 4), ``num_inliers``, ``valid`` and ``reference_frame`` per frame."""
        from flowkit.etl.stages.masks import frame_array

        cfg = self.config
        K = np.asarray(ctx.rect.K_rect, dtype=np.float64)
        B = float(ctx.rect.baseline_m) if cfg.use_depth_at_t else None
        self._invalid: list[int] = []
        self._keyframes: list[int] = []
        self._weak = 0
        self._num_frames = 0  # frames seen: online, ctx.num_frames is 0 (the stream's length is unknown)
        kf0: _Keyframe | None = None
        kf: _Keyframe | None = None
        last: _Frame | None = None
        T_prev = np.eye(4)
        for t, item in enumerate(frames):
            self._num_frames = t + 1
            gray = cv2.cvtColor(np.asarray(item["left"]), cv2.COLOR_RGB2GRAY)
            obj = frame_array(item, inputs, "masks", "object_mask", t)
            tools = frame_array(item, inputs, "masks", "tool_mask", t) if _has(item, inputs, "masks", "tool_mask") else None
            depth = frame_array(item, inputs, "depth", "depth_m", t)
            bg = background_mask(obj, tools, depth, margin_px=cfg.mask_margin_px, depth_edge_mm=cfg.depth_edge_mm)
            if t == 0:
                kf0 = kf = self._keyframe(_Frame(0, gray, bg, depth, np.eye(4)), K)
                self._keyframes.append(0)
                last = _Frame(0, gray, bg, depth, np.eye(4))
                yield _out(np.eye(4), len(kf0.uv_px), True, 0)
                continue
            est, ref = self._estimate(kf0, gray, K, T_prev, depth, B)
            if not self._good(est, kf0):
                if kf is not kf0:
                    e2, r2 = self._estimate(kf, gray, K, T_prev, depth, B)
                    est, ref = _better(est, ref, e2, r2)
                if not self._good(est, kf) and last is not None and last.t != kf.frame:
                    kf = self._keyframe(last, K)
                    self._keyframes.append(last.t)
                    e3, r3 = self._estimate(kf, gray, K, T_prev, depth, B)
                    est, ref = _better(est, ref, e3, r3)
            if est is None or est.num_inliers < cfg.min_inliers:
                self._invalid.append(t)
                yield _out(T_prev, 0, False, -1)
                continue
            used = kf0 if ref == 0 else kf
            T_prev = est.T_cam0_camt
            if self._good(est, used):
                used.forget_movers(T_prev, K, MOVER_GATE * cfg.reprojection_px)
            else:
                self._weak += 1
            last = _Frame(t, gray, bg, depth, T_prev)
            yield _out(T_prev, est.num_inliers, True, ref)

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """The keyframes used (meta) and a warning naming the invalid frames."""
        warnings = []
        inv = getattr(self, "_invalid", [])
        if inv:
            shown = ", ".join(map(str, inv[:10])) + (" ..." if len(inv) > 10 else "")
            warnings.append(
                f"episode {ctx.episode}: the endoscope's motion could not be estimated in {len(inv)} of "
                f"{getattr(self, '_num_frames', ctx.num_frames)} frames (frames {shown}: fewer than egomotion.min_inliers="
                f"{self.config.min_inliers} background points agree); they keep the previous frame's pose. Too "
                "little static textured background outside the object and tool masks? Lower egomotion.min_inliers "
                "or, offline, use a recorded pose stream (egomotion: recorded)")
        meta = {"keyframes": list(getattr(self, "_keyframes", [])), "invalid_frames": len(inv),
                "weak_frames": int(getattr(self, "_weak", 0))}
        return {}, StageOutput(meta=meta, warnings=warnings)

    def _keyframe(self, f: _Frame, K: np.ndarray) -> _Keyframe:
        cfg = self.config
        pts = cv2.goodFeaturesToTrack(f.gray, maxCorners=cfg.max_features, qualityLevel=cfg.feature_quality,
                                      minDistance=cfg.min_distance_px, mask=f.background.astype(np.uint8))
        if pts is None:
            return _Keyframe(f.t, f.gray, np.zeros((0, 2), np.float32), np.zeros((0, 3)))
        uv = pts.reshape(-1, 2).astype(np.float32)
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        z = np.asarray(f.depth_m, dtype=np.float64)[vi, ui]
        ok = np.isfinite(z) & (z > 0)
        uv, z = uv[ok], z[ok]
        rays = np.linalg.solve(K, np.vstack([uv.T.astype(np.float64), np.ones(len(uv))])).T
        p_camk = rays * z[:, None]
        p_cam0 = p_camk @ f.T_cam0_camt[:3, :3].T + f.T_cam0_camt[:3, 3]
        return _Keyframe(f.t, f.gray, uv, p_cam0)

    def _estimate(self, kf: _Keyframe, gray: np.ndarray, K: np.ndarray, T_prev: np.ndarray,
                  depth_t_m: np.ndarray | None = None, baseline_m: float | None = None) -> tuple[PoseEstimate | None, int]:
        cfg = self.config
        if len(kf.uv_px) < 6:
            return None, kf.frame
        guess, _ = project(kf.points_cam0_m, T_prev, K)
        guess = np.where(np.isfinite(guess), guess, kf.uv_px).astype(np.float32)
        lk = {"winSize": (cfg.win_size_px, cfg.win_size_px), "maxLevel": cfg.pyramid_levels,
              "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(kf.gray, gray, kf.uv_px.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(),
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        # backward from where the corners landed, with no prior: started at the keyframe's corners it would
        # come back to them whatever happened, and the check would pass trivially
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, kf.gray, fwd, None, **lk)
        fwd, back = fwd.reshape(-1, 2), back.reshape(-1, 2)
        h, w = gray.shape
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - kf.uv_px, axis=1) <= cfg.fb_max_px)
        ok &= (fwd[:, 0] >= 0) & (fwd[:, 0] <= w - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= h - 1)
        if kf.moving is not None:
            ok &= ~kf.moving
        kf.tracked = (fwd, ok)
        if ok.sum() < 6:
            return None, kf.frame
        est = pose_from_points(kf.points_cam0_m[ok], fwd[ok], K, reprojection_px=cfg.reprojection_px,
                               iterations=cfg.ransac_iterations, guess_T_cam0_camt=T_prev)
        if est is None:
            return None, kf.frame
        full = np.zeros(len(kf.uv_px), dtype=bool)
        full[np.flatnonzero(ok)[est.inliers]] = True
        T = est.T_cam0_camt
        if baseline_m is not None and est.num_inliers >= 6:
            # from PnP's pose and from the previous frame's: the lower joint cost leaves the valley
            T = min((refine_with_depth(kf.points_cam0_m[full], fwd[full], depth_t_m, K, baseline_m, start)
                     for start in (T, T_prev)), key=lambda r: r[1])[0]
        return PoseEstimate(T_cam0_camt=T, inliers=full), kf.frame

    def _good(self, est: PoseEstimate | None, kf: _Keyframe) -> bool:
        cfg = self.config
        return (est is not None and est.num_inliers >= cfg.min_inliers
                and est.num_inliers >= cfg.min_inlier_fraction * len(kf.uv_px))


def _has(item: Mapping[str, Any], inputs: Mapping[str, Arrays], slot: str, name: str) -> bool:
    return f"{slot}.{name}" in item or name in inputs.get(slot, {})


def _better(a: PoseEstimate | None, ra: int, b: PoseEstimate | None, rb: int) -> tuple[PoseEstimate | None, int]:
    """The estimate with more inliers (the later reference on a tie: it is closer in time)."""
    if b is None:
        return a, ra
    if a is None or b.num_inliers >= a.num_inliers:
        return b, rb
    return a, ra


def _out(T: np.ndarray, inliers: int, valid: bool, ref: int) -> Arrays:
    return {"T_cam0_camt_m": np.asarray(T, dtype=np.float64), "num_inliers": np.int32(inliers),
            "valid": np.bool_(valid), "reference_frame": np.int32(ref)}


# ------------------------------------------------------------------------------------------ egomotion: recorded


@dataclass(frozen=True, kw_only=True)
class EgomotionRecordedConfig(StageConfig):
    """The endoscope's recorded poses (robot kinematics, an optical tracker) from a CSV beside the recording."""

    path: str = CAMERA_POSES_NAME
    """The CSV: a name relative to the recording's folder, or an absolute path in which ``{episode}`` is
    replaced by the episode id (e.g. ``/data/poses/{episode}.csv``)."""
    position_unit: str = "m"
    """Unit of the CSV's positions: ``m`` or ``mm``."""

    def __post_init__(self) -> None:
        if self.position_unit not in ("m", "mm"):
            raise ConfigError(f"EgomotionRecordedConfig.position_unit = {self.position_unit!r}; choose m or mm")
        if not self.path:
            raise ConfigError("EgomotionRecordedConfig.path is empty; give camera_poses.csv or an absolute path")


_MATRIX_COLS = tuple(f"m{r}{c}" for r in range(4) for c in range(4))
_QUAT_COLS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def read_camera_poses_csv(path: Path, num_frames: int, fps: float, *, position_unit: str = "m") -> np.ndarray:
    """``T_ref_cam`` (num_frames, 4, 4) float64 metres: the LEFT camera's recorded pose per frame.

    The CSV has a header and one row per pose. Time: a ``frame`` column (integer frame index, every frame
    once) or a ``t_s`` column (seconds since the first frame; poses are interpolated at ``frame / fps``,
    linearly in position and by slerp in rotation, and must cover the episode). Pose: ``m00 ... m33`` (the
    4x4 matrix, row-major) or ``x, y, z, qx, qy, qz, qw`` (position and unit quaternion, scalar last), of
    the left camera (OpenCV axes: x right, y down, z forward) in any fixed frame; positions in
    ``position_unit``. Raises :class:`InputError` naming the file, the row or column and the fix.
    """
    from scipy.spatial.transform import Rotation, Slerp

    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the camera poses ({exc}); fix or remove the file") from None
    if not rows:
        raise InputError(f"{path}: no poses (expected a header and one row per frame; docs/extraction.md)")
    cols = set(rows[0])
    if "frame" in cols:
        time_col = "frame"
    elif "t_s" in cols:
        time_col = "t_s"
    else:
        raise InputError(f"{path}: needs a 'frame' or a 't_s' column, has {sorted(cols)}")
    if set(_MATRIX_COLS) <= cols:
        pose_cols, kind = _MATRIX_COLS, "matrix"
    elif set(_QUAT_COLS) <= cols:
        pose_cols, kind = _QUAT_COLS, "quaternion"
    else:
        raise InputError(f"{path}: needs columns m00..m33 (a 4x4 matrix) or x,y,z,qx,qy,qz,qw, has {sorted(cols)}")
    scale = 1e-3 if position_unit == "mm" else 1.0
    times, poses = [], []
    for i, r in enumerate(rows, start=2):
        try:
            times.append(float(r[time_col]))
            v = np.array([float(r[c]) for c in pose_cols])
        except (TypeError, ValueError):
            raise InputError(f"{path}: row {i} has a value that is not a number; fix the row") from None
        T = np.eye(4)
        if kind == "matrix":
            T = v.reshape(4, 4)
            R = T[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or not np.allclose(T[3], [0, 0, 0, 1]):
                raise InputError(f"{path}: row {i} is not a rigid transform (m00..m22 must be a rotation, the last "
                                 "row 0 0 0 1)")
            T = T.copy()
        else:
            q = v[3:]
            if not abs(np.linalg.norm(q) - 1.0) < 1e-3:
                raise InputError(f"{path}: row {i}: the quaternion (qx, qy, qz, qw) has norm {np.linalg.norm(q):.4f}, "
                                 "not 1")
            T[:3, :3] = Rotation.from_quat(q).as_matrix()
            T[:3, 3] = v[:3]
        T[:3, 3] *= scale
        poses.append(T)
    times_a, poses_a = np.asarray(times), np.stack(poses)
    if time_col == "frame":
        idx = times_a.astype(int)
        if not np.array_equal(np.sort(idx), np.arange(num_frames)) or not np.allclose(times_a, idx):
            raise InputError(f"{path}: the 'frame' column must list every frame 0..{num_frames - 1} exactly once "
                             f"(the recording has {num_frames} frames); it has {len(idx)} rows")
        out = np.empty((num_frames, 4, 4))
        out[idx] = poses_a
        return out
    order = np.argsort(times_a)
    times_a, poses_a = times_a[order], poses_a[order]
    want = np.arange(num_frames) / float(fps)
    if len(times_a) < 2 or times_a[0] > want[0] + 1e-6 or times_a[-1] < want[-1] - 1e-6 or np.any(np.diff(times_a) <= 0):
        raise InputError(f"{path}: the t_s column must increase strictly and cover 0..{want[-1]:.3f} s (the "
                         f"episode's {num_frames} frames at {fps:g} fps); it covers {times_a[0]:.3f}..{times_a[-1]:.3f} s")
    slerp = Slerp(times_a, Rotation.from_matrix(poses_a[:, :3, :3]))
    out = np.tile(np.eye(4), (num_frames, 1, 1))
    out[:, :3, :3] = slerp(want).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(want, times_a, poses_a[:, k, 3])
    return out


def rectified_motion(T_ref_cam: np.ndarray, R1: np.ndarray) -> np.ndarray:
    """Recorded left-camera poses (T, 4, 4) -> ``T_cam0_camt`` of the RECTIFIED left camera, (T, 4, 4).

    ``T_cam0_camt = T_ref_cam[0]^-1 @ T_ref_cam[t]`` in the raw left camera, conjugated by the rectifying
    rotation ``R1`` (raw left -> rectified left): ``T_rect0_rectt = S @ T_cam0_camt @ S^-1``, ``S = [R1, 0]``.
    """
    T = np.asarray(T_ref_cam, dtype=np.float64)
    inv0 = invert_pose(T[0])
    S = np.eye(4)
    S[:3, :3] = np.asarray(R1, dtype=np.float64)
    S_inv = invert_pose(S)
    return np.stack([S @ (inv0 @ Ti) @ S_inv for Ti in T])


def resolve_poses_path(ctx: Any, template: str) -> Path:
    """Where ``egomotion: recorded`` reads the poses: ``template`` with ``{episode}`` replaced, made absolute
    against the recording's folder (``ctx.recording_dir``, set by the runner) when relative."""
    p = Path(template.replace("{episode}", str(ctx.episode)))
    if p.is_absolute():
        return p
    base = getattr(ctx, "recording_dir", None)
    if base is None:
        raise ConfigError(
            f"egomotion.path = {template!r} is relative but this run does not say where episode {ctx.episode}'s "
            "recording is; give an absolute path, e.g. --set 'egomotion.path=/data/videos/{episode}/camera_poses.csv'")
    return Path(base) / p


@register_stage
class EgomotionRecorded(EpisodeStage):
    """``egomotion: recorded``: ``T_cam0_camt`` from a recorded pose stream (:func:`read_camera_poses_csv`)."""

    name = "egomotion"
    impl = "recorded"
    version = "1"
    config_cls = EgomotionRecordedConfig
    inputs = ()
    outputs = OUTPUTS

    def online_problem(self) -> str | None:
        """Always: the poses are a file beside a recording, which a live stream has not (the online driver
        refuses the pipeline with this reason and fix)."""
        return ("egomotion: recorded reads the endoscope's poses from a CSV beside a recording (egomotion.path), "
                "and a live stream has no recording; for flowkit deploy / OnlinePerception use egomotion: pnp "
                "(causal: the motion from the images, frame by frame), e.g. --set egomotion.impl=pnp, or run "
                "flowkit extract offline")

    def external_files(self, ctx: Any) -> list[Path]:
        """The pose CSV: its content is part of the cache key (editing it recomputes the stage)."""
        return [resolve_poses_path(ctx, self.config.path)]

    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Read the CSV, move it into the rectified frame-0 camera; every frame valid, 0 inliers, reference 0."""
        path = resolve_poses_path(ctx, self.config.path)
        if not path.is_file():
            raise StageError(f"{path} does not exist: egomotion: recorded needs the endoscope's poses there "
                             "(docs/extraction.md, 'Moving endoscopes'), or use egomotion: pnp",
                             episode=ctx.episode, stage=self.name)
        T_ref_cam = read_camera_poses_csv(path, int(ctx.num_frames), float(ctx.fps),
                                          position_unit=self.config.position_unit)
        T = rectified_motion(T_ref_cam, ctx.rect.R1)
        n = len(T)
        arrays = {"T_cam0_camt_m": T, "num_inliers": np.zeros(n, np.int32), "valid": np.ones(n, bool),
                  "reference_frame": np.zeros(n, np.int32)}
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        return arrays, StageOutput(meta={"path": str(path), "sha256": digest})
