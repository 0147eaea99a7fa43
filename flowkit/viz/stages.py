"""rerun views of the foundation stages: rectified images, disparity, depth, 3D points, camera frusta.

Entity tree::

    world/camera                      static: T_world_rect (rectified left camera in the world)
    world/camera/left                 static: Pinhole(K_rect)        -> frustum
    world/camera/left/image           rectified left image
    world/camera/left/depth           DepthImage(depth_m, meter=1)   -> back-projected in 3D
    world/camera/right                static: Pinhole + offset by the baseline
    world/camera/right/image          rectified right image
    world/points                      3D points from depth, coloured from the left image (world frame)
    images/disparity                  disparity (pixels) as a depth image
"""

from __future__ import annotations

import numpy as np

from flowkit.viz.rr import Rec


def log_rig(rec: Rec, K_rect: np.ndarray, baseline_m: float, T_world_rect: np.ndarray, image_size: tuple[int, int]) -> None:
    """Static camera frusta of the rectified pair."""
    w, h = image_size
    rec.log("world/camera", rec.Transform3D(translation=T_world_rect[:3, 3], mat3x3=T_world_rect[:3, :3]), static=True)
    rec.log("world/camera/left", rec.Pinhole(image_from_camera=K_rect, resolution=[w, h],
                                             camera_xyz=rec.ViewCoordinates.RDF), static=True)
    rec.log("world/camera/right", rec.Transform3D(translation=[baseline_m, 0.0, 0.0]), static=True)
    rec.log("world/camera/right", rec.Pinhole(image_from_camera=K_rect, resolution=[w, h],
                                              camera_xyz=rec.ViewCoordinates.RDF), static=True)


def log_frames(rec: Rec, left: np.ndarray, right: np.ndarray) -> None:
    """Rectified stereo images of the current frame."""
    rec.log("world/camera/left/image", rec.Image(left))
    rec.log("world/camera/right/image", rec.Image(right))


def log_disparity(rec: Rec, disparity_px: np.ndarray) -> None:
    """Disparity (pixels, NaN invalid) as a 2D depth image."""
    d = np.nan_to_num(np.asarray(disparity_px, np.float32), nan=0.0)
    rec.log("images/disparity", rec.DepthImage(d, meter=1.0, colormap="turbo"))


def log_depth(rec: Rec, depth_m: np.ndarray, K_rect: np.ndarray, T_world_rect: np.ndarray,
              left: np.ndarray | None = None, stride: int = 4) -> None:
    """Depth image under the left pinhole, and subsampled 3D points in the world frame coloured from the image."""
    z = np.nan_to_num(np.asarray(depth_m, np.float32), nan=0.0)
    rec.log("world/camera/left/depth", rec.DepthImage(z, meter=1.0))
    zs = z[::stride, ::stride]
    v, u = np.mgrid[0:z.shape[0]:stride, 0:z.shape[1]:stride]
    ok = zs > 0
    pts = np.stack([(u[ok] - K_rect[0, 2]) / K_rect[0, 0] * zs[ok], (v[ok] - K_rect[1, 2]) / K_rect[1, 1] * zs[ok], zs[ok]], -1)
    pts_w = pts @ T_world_rect[:3, :3].T + T_world_rect[:3, 3]
    colors = left[::stride, ::stride][ok] if left is not None else None
    rec.log("world/points", rec.Points3D(pts_w, colors=colors, radii=0.0004))
