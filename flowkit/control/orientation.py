"""Grasp orientation from the object's geometry at the grasp point (paper Sec. III-D).

The tip frame follows :func:`flowkit.sim.tasks.base.grasp_pose` (the scripted expert): columns
``x`` = jaw hinge, ``y = z x x``, ``z`` = approach axis pointing from the tool into the object; the jaw
midpoint lies half a jaw length beyond the tip along ``z``. All vectors are in the canonical object frame.

- **Tissue**: the outward surface normal ``n`` at the grasp point is the least principal direction of its
  ``k`` nearest cloud points, signed toward ``up_dir`` (out of the surface, toward the tools). The
  approach is ``-n`` ("the gripper points opposite to the local surface normal"), blended toward the
  arm's shaft by ``tilt``. The hinge is the arm's current ``x`` axis projected perpendicular to ``z``: of
  all hinges it is the one reached by the smallest turn about the approach axis.
- **Needle**: the local tangent is the principal direction of the cloud points within ``radius_m`` of the
  grasp point, and the hinge lies along it (as in the needle experts). The approach comes from above the
  needle: opposite the normal of the needle's best-fit plane, signed toward ``up_dir`` (for a straight
  needle, whose plane is undefined: ``up_dir`` made perpendicular to the tangent), blended toward the
  shaft by ``tilt``. The tangent's sign is chosen to agree with the arm's current ``x`` (the jaws are
  symmetric, so this is the same grasp with the least wrist turn).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

_EPS = 1e-9


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not n > _EPS:
        raise ValueError(f"cannot normalise a zero-length vector {v.tolist()}")
    return v / n


def _perpendicular(z: np.ndarray) -> np.ndarray:
    """Some unit vector perpendicular to unit ``z`` (the world axis least aligned with it, projected)."""
    e = np.eye(3)[int(np.argmin(np.abs(z)))]
    return _unit(e - (e @ z) * z)


def _pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(singular values (3,) descending, principal directions (3, 3) as rows) of centred ``points``."""
    p = np.asarray(points, dtype=np.float64)
    _, s, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=True)
    s = np.concatenate([s, np.zeros(3 - s.size)]) if s.size < 3 else s
    return s, vt


def surface_normal(cloud_m: np.ndarray, point_m: np.ndarray, *, up_dir: np.ndarray, k: int = 16) -> np.ndarray:
    """(3,) unit outward normal of the cloud at ``point_m``: PCA of its ``k`` nearest points, toward ``up_dir``.

    Args:
        cloud_m: (N, 3) object cloud P_t, metres, object frame; N >= 3.
        point_m: (3,) the grasp point, same frame.
        up_dir: (3,) direction out of the surface (toward the tools); the normal's sign makes ``n . up >= 0``.
        k: neighbours used (at most N).
    """
    cloud = np.asarray(cloud_m, dtype=np.float64).reshape(-1, 3)
    up = _unit(up_dir)
    if cloud.shape[0] < 3:
        raise ValueError(f"surface_normal: need at least 3 cloud points, got {cloud.shape[0]}")
    _, nn = cKDTree(cloud).query(np.asarray(point_m, dtype=np.float64).reshape(3), k=min(k, cloud.shape[0]))
    s, vt = _pca(cloud[np.atleast_1d(nn)])
    if s[1] <= _EPS:  # neighbours on one line or one point: no plane, take up
        return up
    n = vt[2]
    return n if n @ up >= 0 else -n


def needle_tangent(cloud_m: np.ndarray, point_m: np.ndarray, *, radius_m: float) -> np.ndarray:
    """(3,) unit local tangent of a needle cloud at ``point_m`` (sign arbitrary).

    The principal direction of the cloud points within ``radius_m`` of ``point_m``; with fewer than 3
    there, the 3 nearest points.
    """
    cloud = np.asarray(cloud_m, dtype=np.float64).reshape(-1, 3)
    if cloud.shape[0] < 2:
        raise ValueError(f"needle_tangent: need at least 2 cloud points, got {cloud.shape[0]}")
    p = np.asarray(point_m, dtype=np.float64).reshape(3)
    tree = cKDTree(cloud)
    nn = tree.query_ball_point(p, radius_m)
    if len(nn) < 3:
        _, nn = tree.query(p, k=min(3, cloud.shape[0]))
    s, vt = _pca(cloud[np.atleast_1d(nn)])
    if s[0] <= _EPS:
        raise ValueError("needle_tangent: the cloud points near the grasp point coincide; no tangent")
    return vt[0]


def needle_plane_normal(cloud_m: np.ndarray, tangent: np.ndarray, *, up_dir: np.ndarray, flat_ratio: float = 0.05) -> np.ndarray:
    """(3,) unit normal of the needle's best-fit plane, signed toward ``up_dir``.

    A straight (or nearly straight: 2nd/1st singular value below ``flat_ratio``) needle has no plane: the
    result is then ``up_dir`` made perpendicular to ``tangent``.
    """
    up = _unit(up_dir)
    t = _unit(tangent)
    s, vt = _pca(np.asarray(cloud_m, dtype=np.float64).reshape(-1, 3))
    if s[0] > _EPS and s[1] >= flat_ratio * s[0]:
        n = vt[2]
    else:
        n = up - (up @ t) * t
        n = _unit(n) if np.linalg.norm(n) > _EPS else _perpendicular(t)
    return n if n @ up >= 0 else -n


def approach_axis(normal_out: np.ndarray, shaft_dir: np.ndarray | None, tilt: float) -> np.ndarray:
    """(3,) unit approach ``z``: ``-normal_out`` blended toward ``shaft_dir`` (remote centre -> tip) by ``tilt``.

    ``tilt = 0`` or ``shaft_dir is None``: exactly ``-normal_out``. A blend that cancels (a shaft exactly
    opposite the approach) also falls back to ``-normal_out``.
    """
    z0 = -_unit(normal_out)
    if shaft_dir is None or tilt == 0:
        return z0
    z = (1.0 - tilt) * z0 + tilt * _unit(shaft_dir)
    return z / np.linalg.norm(z) if np.linalg.norm(z) > 1e-6 else z0


def rotation_from_axes(z: np.ndarray, hinge_hint: np.ndarray, R_current: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) R with columns ``x`` (hinge), ``y = z x x``, ``z``.

    ``x`` is ``hinge_hint`` projected perpendicular to ``z``; when that projection vanishes, the arm's
    current ``x`` (then ``y``) axis projected, else any perpendicular. The sign of ``x`` is chosen to agree
    with the arm's current ``x`` axis when ``R_current`` is given (the jaws are symmetric).
    """
    z = _unit(z)
    hints = [np.asarray(hinge_hint, dtype=np.float64).reshape(3)]
    if R_current is not None:
        Rc = np.asarray(R_current, dtype=np.float64)
        hints += [Rc[:, 0], Rc[:, 1]]
    x = None
    for h in hints:
        proj = h - (h @ z) * z
        if np.linalg.norm(proj) > 1e-6 * max(np.linalg.norm(h), 1.0):
            x = _unit(proj)
            break
    if x is None:
        x = _perpendicular(z)
    if R_current is not None and x @ np.asarray(R_current, dtype=np.float64)[:, 0] < 0:
        x = -x
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def tissue_grasp_rotation(
    cloud_m: np.ndarray, point_m: np.ndarray, *, up_dir: np.ndarray, R_current: np.ndarray,
    shaft_dir: np.ndarray | None = None, tilt: float = 0.35, k: int = 16,
) -> np.ndarray:
    """(3, 3) tip rotation for grasping tissue at ``point_m`` (module docstring: approach opposite the
    normal, tilted toward the shaft; hinge = the current ``x`` projected)."""
    n = surface_normal(cloud_m, point_m, up_dir=up_dir, k=k)
    z = approach_axis(n, shaft_dir, tilt)
    Rc = np.asarray(R_current, dtype=np.float64)
    return rotation_from_axes(z, Rc[:, 0], Rc)


def needle_grasp_rotation(
    cloud_m: np.ndarray, point_m: np.ndarray, *, up_dir: np.ndarray, R_current: np.ndarray,
    shaft_dir: np.ndarray | None = None, tilt: float = 0.35, radius_m: float = 0.004,
) -> np.ndarray:
    """(3, 3) tip rotation for grasping a needle at ``point_m``: hinge along the local tangent, approach from
    above perpendicular to it (``up`` with its tangent component removed; the needle-plane normal only when the
    tangent is vertical), tilted toward the shaft (module docstring)."""
    try:
        t = needle_tangent(cloud_m, point_m, radius_m=radius_m)
    except ValueError:
        # A degenerate cloud around the point (a thin needle seen at low resolution): no tangent can be read, so
        # the hinge keeps the arm's current x axis (the least wrist turn) and the approach comes from above.
        t = _unit(np.asarray(R_current, dtype=np.float64)[:, 0])
    # Approach from above, perpendicular to the local tangent ("relative to the local needle tangent", Sec. III-D),
    # not opposite the needle's plane normal: a needle resting on its edge (the simulator's, and a needle held by
    # the other arm) has a horizontal plane normal, and approaching along it drives the wrist out of range.
    up = _unit(up_dir)
    n = up - (up @ t) * t
    n = _unit(n) if np.linalg.norm(n) > _EPS else needle_plane_normal(cloud_m, t, up_dir=up_dir)
    z = approach_axis(n, shaft_dir, tilt)
    return rotation_from_axes(z, t, np.asarray(R_current, dtype=np.float64))


def grasp_tip_pose(point_m: np.ndarray, R: np.ndarray, *, jaw_length_m: float, standoff_m: float = 0.0) -> np.ndarray:
    """(4, 4) T_obj_tip putting the jaw midpoint on ``point_m``: ``tip = point - (jaw/2 + standoff) z``.

    Same placement as :func:`flowkit.sim.tasks.base.grasp_pose`; ``standoff_m > 0`` is the pre-grasp pose.
    """
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(point_m, dtype=np.float64).reshape(3) - (0.5 * jaw_length_m + standoff_m) * T[:3, 2]
    return T
