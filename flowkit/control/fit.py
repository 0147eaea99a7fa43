"""The contact-weighted rigid fit of Eq. (10) with the weights of Eq. (11).

For one future step ``t+h``, Eq. (10) finds the end-effector motion ``(dR, du)`` about ``p_t`` that best
carries the queries ``q_t`` onto their predicted positions ``q_{t+h}``::

    dR*, du* = argmin_{R in SO(3), u}  sum_i w_i || p_t + u + R (q_t^i - p_t) - q_{t+h}^i ||^2,
    w_i = c_i / sum_j c_j                                                     (Eq. 11)

It is a weighted Procrustes problem. With the weighted centroids ``c = sum w_i q_t^i`` and
``c' = sum w_i q_{t+h}^i``, the optimal ``R`` aligns the centred sets (``scipy``'s ``align_vectors``,
a weighted Kabsch) and ``u = c' - p_t - R (c - p_t)``. The rigid motion ``x -> R x + c' - R c`` does not
depend on ``p_t``; ``p_t`` only decides how it is split into ``(R, u)``.

Degenerate supports (explicit fallbacks, never NaN):

- **Collinear** (a needle segment; 2nd/1st singular value of the weighted, centred ``q_t`` below
  ``collinear_ratio``): the rotation about the line is unobservable. ``R`` is the *minimal* rotation
  taking the weighted principal direction ``d`` of ``q_t`` onto that of ``q_{t+h}``, ``d'``, with the
  sign of ``d'`` chosen so ``d . d' >= 0`` (the line's direction has no sign, so a reversed point order
  never flips the tool; a swing of the line beyond 90 degrees in one step is read as the shorter swing
  the other way); no rotation about the tangent. ``rank_deficient`` is True.
- **A single point, or all points equal**: pure translation ``R = I``, ``u = c' - c``; ``rank_deficient``.
- **Zero total weight**: ``ValueError``; the caller holds still.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

#: Below this weighted spread (metres) a point set counts as one point.
POINT_SPREAD_M = 1e-9


@dataclass(frozen=True, eq=False)
class RigidDelta:
    """The solution of Eq. (10) for one future step, object frame."""

    dR: np.ndarray
    """(3, 3) rotation Delta R*_{t+h}; the commanded orientation is ``dR @ R_t``."""
    du: np.ndarray
    """(3,) translation Delta u*_{t+h}, metres; the commanded position is ``p_t + du``."""
    rank_deficient: bool
    """True when the support was collinear or a single point and a fallback gave ``dR``."""
    residual_m: float = 0.0
    """Weighted RMS residual of Eq. (10) at the solution, metres (sqrt of the minimised sum)."""


def contact_weights(contact: np.ndarray) -> np.ndarray:
    """Eq. (11): ``w_i = c_i / sum_j c_j`` over the support set.

    Args:
        contact: (n,) predicted contact scores ``c_{t+h}^i`` in [0, 1]; negative values count as 0.

    Returns:
        (n,) float64 weights, non-negative, summing to 1.

    Raises:
        ValueError: the scores are not finite, or sum to zero (no contact: the fit is undefined and the
            caller holds still).
    """
    c = np.asarray(contact, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(c)):
        raise ValueError("contact_weights: contact scores must be finite (got NaN or inf)")
    c = np.clip(c, 0.0, None)
    total = c.sum()
    if not total > 0:
        raise ValueError(f"contact_weights: the {c.size} contact scores sum to 0; Eq. (11) is undefined (hold still)")
    return c / total


def _principal_direction(centred: np.ndarray, sqrt_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(singular values (<=3,), first right singular vector (3,)) of the weighted, centred points."""
    _, s, vt = np.linalg.svd(centred * sqrt_w[:, None], full_matrices=False)
    return s, vt[0]


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector ``a`` onto unit vector ``b`` (about ``a x b``).

    ``a . b`` must be >= 0 here (the caller picks the sign), so the antiparallel case never arises; a
    numerically antiparallel pair returns the identity rather than an arbitrary half turn.
    """
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    cos = float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, cos)).as_matrix()


def weighted_rigid_fit(
    q_t: np.ndarray,
    q_th: np.ndarray,
    weights: np.ndarray,
    p_t: np.ndarray,
    *,
    collinear_ratio: float = 0.05,
) -> RigidDelta:
    """Solve Eq. (10) for one future step with weights ``weights`` (normalised as in Eq. 11).

    Args:
        q_t: (n, 3) support queries at time t, metres, object frame.
        q_th: (n, 3) their predicted positions at t+h (``q_t + flow``), same frame.
        weights: (n,) non-negative weights (contact scores; normalised here to sum 1, Eq. 11).
        p_t: (3,) end-effector position at time t, the pivot of Eq. (10), same frame.
        collinear_ratio: 2nd/1st singular-value ratio of the weighted spread below which the support is
            collinear and the documented fallback is used (module docstring).

    Returns:
        :class:`RigidDelta` with finite ``dR``, ``du``.

    Raises:
        ValueError: shapes disagree, inputs are not finite, or the weights sum to zero.
    """
    a = np.asarray(q_t, dtype=np.float64)
    b = np.asarray(q_th, dtype=np.float64)
    p = np.asarray(p_t, dtype=np.float64).reshape(3)
    if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape:
        raise ValueError(f"weighted_rigid_fit: q_t {a.shape} and q_th {b.shape} must both be (n, 3)")
    if a.shape[0] == 0:
        raise ValueError("weighted_rigid_fit: empty support set; Eq. (10) is undefined (hold still)")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(p))):
        raise ValueError("weighted_rigid_fit: q_t, q_th and p_t must be finite")
    w_in = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w_in.shape[0] != a.shape[0]:
        raise ValueError(f"weighted_rigid_fit: {w_in.shape[0]} weights for {a.shape[0]} points")
    w = contact_weights(w_in)  # Eq. (11)

    c = w @ a
    c2 = w @ b
    A = a - c
    B = b - c2
    sw = np.sqrt(w)
    s, d = _principal_direction(A, sw)
    rank_deficient = True
    if s[0] <= POINT_SPREAD_M:
        R = np.eye(3)  # a single point: only the translation is observable
    elif s.shape[0] < 2 or s[1] < collinear_ratio * s[0]:
        # Collinear: rotate the line onto its predicted direction, nothing about it.
        s2, d2 = _principal_direction(B, sw)
        if s2[0] <= POINT_SPREAD_M:
            R = np.eye(3)
        else:
            if d @ d2 < 0:
                d2 = -d2
            R = minimal_rotation(d, d2)
    else:
        rank_deficient = False
        # align_vectors(a, b) returns C with a ~ C b: here q_th - c' ~ R (q_t - c).
        rot, _ = Rotation.align_vectors(B, A, weights=w)
        R = rot.as_matrix()
    u = c2 - p - R @ (c - p)
    res = p + u + (a - p) @ R.T - b
    residual = float(np.sqrt(max(float(w @ np.sum(res * res, axis=1)), 0.0)))
    return RigidDelta(dR=R, du=u, rank_deficient=rank_deficient, residual_m=residual)
