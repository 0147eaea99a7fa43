"""rerun views of the extraction stages (masks ... pointclouds), one ``log_<stage>`` per stage.

Each logger is ``log_<stage>(rr, arrays, t, *, K_rect)``: ``rr`` is a :class:`flowkit.viz.rr.Rec` (or the
``rerun`` module: anything with ``log`` and the archetypes), ``arrays`` the stage's cached arrays, ``t`` the
frame. Entity tree (extends :mod:`flowkit.viz.stages`)::

    world/camera/left/image/masks         SegmentationImage: 1 object, 2 + i tool i
    world/camera/left/image/roi           Boxes2D: the disparity region of interest
    world/camera/left/image/queries       Points2D: frame-0 queries (frame 0 only) / tracked queries
    world/camera/left/image/tool_kp       Points2D: jaw keypoints, one class per tool
    world/object                          Transform3D: canonical object frame (I, origin_world_m)
    world/object/queries                  Points3D: lifted queries, coloured by contact when known
    world/object/queries_smooth           Points3D: spline-smoothed queries
    world/object/tools/<i>/jaw            Points3D + LineStrips3D: jaw keypoints; radius grows when closed
    world/object/points                   Points3D: the object point cloud P_t
    plots/contact_max                     Scalars: max_i c_t^i

Compute never imports rerun; only this module knows entity paths.
"""

from __future__ import annotations

from typing import Any

import numpy as np

OBJECT = "world/object"
IMAGE = "world/camera/left/image"


def _finite_rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    return a[np.all(np.isfinite(a), axis=-1)]


def log_masks(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """Object/tool masks of frame ``t`` as one segmentation image, and the ROI box."""
    obj = np.asarray(arrays["object_mask"][t]) > 0
    bits = np.asarray(arrays["tool_mask"][t]).astype(np.uint8)
    seg = np.zeros(obj.shape, dtype=np.uint8)
    seg[obj] = 1
    for i in range(8):
        seg[(bits & np.uint8(1 << i)) > 0] = 2 + i
    rr.log(f"{IMAGE}/masks", rr.SegmentationImage(seg))
    if "roi" in arrays:
        u0, v0, u1, v1 = (int(x) for x in np.asarray(arrays["roi"][t]))
        rr.log(f"{IMAGE}/roi", rr.Boxes2D(array=[[u0, v0, u1 - u0, v1 - v0]], array_format=rr.Box2DFormat.XYWH))


def log_queries(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """The frame-0 queries in the image (logged at frame 0 only; later frames show tracks2d)."""
    if t != 0:
        return
    rr.log(f"{IMAGE}/queries", rr.Points2D(_finite_rows(arrays["queries_uv"]), radii=1.5, colors=[255, 220, 0]))


def log_tracks2d(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """Visible query tracks and jaw keypoints of frame ``t`` in the left rectified image."""
    uv = np.asarray(arrays["tracks_uv"][t], dtype=np.float32)
    vis = np.asarray(arrays["visible"][t], dtype=bool)
    rr.log(f"{IMAGE}/queries", rr.Points2D(uv[vis], radii=1.5, colors=[255, 220, 0]))
    kp = np.asarray(arrays["tool_kp_uv"][t], dtype=np.float32)  # (n_tools, 3, 2)
    kv = np.asarray(arrays["tool_kp_visible"][t], dtype=bool)
    cls = np.repeat(np.arange(kp.shape[0]) + 2, 3).reshape(kp.shape[:2])
    rr.log(f"{IMAGE}/tool_kp", rr.Points2D(kp[kv], class_ids=cls[kv], radii=2.0))


def log_lift3d(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """The object frame and the visible lifted queries of frame ``t`` in it."""
    origin = np.asarray(arrays["origin_world_m"], dtype=np.float64)
    rr.log(OBJECT, rr.Transform3D(translation=origin), static=True)
    q = np.asarray(arrays["queries_obj_m"][t], dtype=np.float32)
    vis = np.asarray(arrays["visibility"][t], dtype=bool)
    rr.log(f"{OBJECT}/queries", rr.Points3D(q[vis], radii=0.0006, colors=[255, 220, 0]))


def log_splines(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """Smoothed query positions of frame ``t`` (object frame)."""
    rr.log(f"{OBJECT}/queries_smooth", rr.Points3D(_finite_rows(arrays["queries_smooth_m"][t]), radii=0.0005))


def log_tools(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """Each tool's jaw (tip 1 - base - tip 2) in the object frame; larger markers while closed."""
    pts = np.asarray(arrays["jaw_points_obj_m"][t], dtype=np.float32)  # (n, 3, 3)
    closed = np.asarray(arrays["jaw_closed"][t], dtype=bool)
    for i in range(pts.shape[0]):
        p = pts[i]
        ok = np.all(np.isfinite(p), axis=1)
        radius = 0.0012 if closed[i] else 0.0006
        rr.log(f"{OBJECT}/tools/{i}/jaw", rr.Points3D(p[ok], radii=radius, class_ids=np.full(int(ok.sum()), 2 + i)))
        if ok.all():
            rr.log(f"{OBJECT}/tools/{i}/jaw_lines", rr.LineStrips3D([p[[0, 2, 1]]]))


def log_contact(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """The largest contact score of frame ``t`` as a time series (this logger sees only contact's arrays,
    not the query positions; colour queries by contact in a blueprint from both)."""
    c = np.asarray(arrays["contact"][t], dtype=np.float32)
    rr.log("plots/contact_max", rr.Scalars(float(c.max()) if c.size else 0.0))


def log_pointclouds(rr: Any, arrays: dict[str, np.ndarray], t: int, *, K_rect: np.ndarray) -> None:
    """The real (non-repeated) points of P_t in the object frame."""
    n = int(np.asarray(arrays["count"][t]))
    rr.log(f"{OBJECT}/points", rr.Points3D(np.asarray(arrays["points_obj_m"][t][:n], dtype=np.float32), radii=0.0003))
