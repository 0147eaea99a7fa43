"""PSM kinematics from the dVRK modified-DH table, in pure numpy (frames relative to the RCM).

Craig convention: ``T_{i-1,i} = RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``, ``theta = q + offset``
(revolute) or ``d = q + offset`` (prismatic). The DH base is the remote centre of motion: the yaw, pitch
and insertion axes meet there, so every joint vector keeps the shaft through the RCM by construction.
The tool-tip frame is DH frame 6 rotated by :data:`R_6_TIP` (origin at the jaw pivot, z along the jaws).

IK is closed form with the RCM structure (plane of the wrist -> wrist-pitch point -> shaft direction and
insertion -> roll, wrist pitch, wrist yaw) and enumerates every branch, so "no branch within the limits"
means the target is unreachable; a bounded least-squares fallback covers the one degenerate geometry
(the wrist-yaw axis passing through the RCM).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowkit.robots.dvrk.configuration_dvrk import PSM_LOWER, PSM_UPPER
from flowkit.robots.transforms import log_rotation, pose_error

PI = math.pi


@dataclass(frozen=True)
class DHRow:
    """One modified-DH row; ``offset`` adds to theta (revolute) or d (prismatic)."""

    name: str
    kind: str  # "R" or "P"
    alpha: float
    a: float
    theta: float
    d: float
    offset: float


# The dVRK PSM with a large needle driver (docs/robots.md reproduces this table).
PSM_DH: tuple[DHRow, ...] = (
    DHRow("outer_yaw", "R", +PI / 2, 0.0, 0.0, 0.0, +PI / 2),
    DHRow("outer_pitch", "R", -PI / 2, 0.0, 0.0, 0.0, -PI / 2),
    DHRow("insertion", "P", +PI / 2, 0.0, 0.0, 0.0, -0.4318),
    DHRow("roll", "R", 0.0, 0.0, 0.0, 0.4162, 0.0),
    DHRow("wrist_pitch", "R", -PI / 2, 0.0, 0.0, 0.0, -PI / 2),
    DHRow("wrist_yaw", "R", -PI / 2, 0.0091, 0.0, 0.0, -PI / 2),
)
R_6_TIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
"""Rotation of the tool-tip frame in DH frame 6."""

WRIST_PITCH_TO_YAW_M = PSM_DH[5].a  # 0.0091
# Wrist-pitch point along the shaft from the RCM: q3 + (-0.4318) + 0.4162 = q3 - 0.0156.
SHAFT_TO_WRIST_OFFSET_M = PSM_DH[2].offset + PSM_DH[3].d  # -0.0156

LOWER = np.array(PSM_LOWER[:6])
UPPER = np.array(PSM_UPPER[:6])


def dh_matrix(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """(4, 4) modified-DH transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -sa * d],
        [st * sa, ct * sa, ca, ca * d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """T_rcm_i for i = 1..6 (DH frames) for joints ``q`` (6,)."""
    T = np.eye(4)
    out = []
    for row, qi in zip(PSM_DH, q):
        theta, d = (qi + row.offset, row.d) if row.kind == "R" else (row.theta, qi + row.offset)
        T = T @ dh_matrix(row.alpha, row.a, theta, d)
        out.append(T)
    return out


def fk_rcm_tip(q: np.ndarray) -> np.ndarray:
    """(4, 4) T_rcm_tip for joints ``q`` (6,): yaw, pitch (rad), insertion (m), roll, wrist pitch, wrist yaw."""
    T = dh_frames(np.asarray(q, float))[-1].copy()
    T[:3, :3] = T[:3, :3] @ R_6_TIP
    return T


def shaft_direction_rcm(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """(3,) unit shaft direction (toward the tip) in the RCM frame: z of DH frame 3.

    z3 = (sin(q1) cos(q2), -sin(q2), -cos(q1) cos(q2)); at q1 = q2 = 0 the shaft points along -z.
    """
    return np.array([math.sin(yaw_rad) * math.cos(pitch_rad), -math.sin(pitch_rad),
                     -math.cos(yaw_rad) * math.cos(pitch_rad)])


def _wrap(a: float) -> float:
    return (a + PI) % (2 * PI) - PI


def _violation(q: np.ndarray, tol: float = 1e-9) -> float:
    return float(np.sum(np.maximum(LOWER - tol - q, 0) + np.maximum(q - UPPER - tol, 0)))


def ik_rcm_candidates(T_rcm_tip: np.ndarray) -> list[np.ndarray]:
    """Every closed-form joint solution (6,) of ``T_rcm_tip``, limits not yet applied (roll also +-2 pi).

    Empty when the geometry is degenerate (wrist-yaw axis through the RCM).
    """
    p = T_rcm_tip[:3, 3]
    R6 = T_rcm_tip[:3, :3] @ R_6_TIP.T
    x6, z6 = R6[:, 0], R6[:, 2]
    n = np.cross(p, z6)
    if np.linalg.norm(n) < 1e-9:
        return []
    n /= np.linalg.norm(n)
    out = []
    for s in (1.0, -1.0):
        z5 = s * n  # wrist-pitch axis: normal of the plane holding the RCM, the shaft and the yaw axis
        x5 = np.cross(z6, z5)  # y5 = z6, so x5 = y5 x z5
        w = p - WRIST_PITCH_TO_YAW_M * x5  # wrist-pitch point, on the shaft
        r = float(np.linalg.norm(w))
        if r < 1e-12:
            continue
        # w = (q3 - 0.0156) z3: wrist in front of the RCM (q3 > 0.0156) or, rarely, behind it.
        for sign in (1.0, -1.0):
            z3 = sign * w / r
            q3 = sign * r - SHAFT_TO_WRIST_OFFSET_M
            q2 = math.asin(max(-1.0, min(1.0, -z3[1])))
            q1 = math.atan2(z3[0], -z3[2])
            T3 = dh_frames(np.array([q1, q2, q3, 0.0, 0.0, 0.0]))[2]
            v = T3[:3, :3].T @ z5  # = (-sin q4, cos q4, 0)
            q4 = math.atan2(-v[0], v[1])
            frames = dh_frames(np.array([q1, q2, q3, q4, 0.0, 0.0]))
            u = frames[3][:3, :3].T @ x5  # = (cos th5, 0, -sin th5)
            q5 = _wrap(math.atan2(-u[2], u[0]) - PSM_DH[4].offset)
            T5 = dh_frames(np.array([q1, q2, q3, q4, q5, 0.0]))[4]
            u6 = T5[:3, :3].T @ x6  # = (cos th6, 0, -sin th6)
            q6 = _wrap(math.atan2(-u6[2], u6[0]) - PSM_DH[5].offset)
            for k in (0.0, 2 * PI, -2 * PI):
                out.append(np.array([q1, q2, q3, q4 + k, q5, q6]))
    return out


@dataclass(frozen=True)
class PsmIKSolution:
    """Best joint solution (6,), its residual and why it failed (empty when it succeeded)."""

    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    success: bool
    message: str
    iterations: int


def ik_rcm_tip(T_rcm_tip: np.ndarray, q_seed: np.ndarray, *, tol_m: float = 1e-6,
               tol_rad: float = 1e-6) -> PsmIKSolution:
    """Joints reaching ``T_rcm_tip`` within the limits, closest to ``q_seed`` (6,); never raises.

    Among the exact closed-form branches the one within limits nearest the seed wins; if none is within
    limits, the message names the least-violated joint.
    """
    q_seed = np.asarray(q_seed, float)
    cands = ik_rcm_candidates(T_rcm_tip)
    iterations = 0
    if not cands:  # degenerate plane: numerical refinement from the seed
        q, iterations = _least_squares(T_rcm_tip, q_seed)
        cands = [q]
    scored = []
    for q in cands:
        pe, re = pose_error(T_rcm_tip, fk_rcm_tip(q))
        scored.append((_violation(q), pe > tol_m or re > tol_rad, float(np.sum((q - q_seed) ** 2)), pe, re, q))
    valid = [c for c in scored if c[0] == 0.0 and not c[1]]
    if valid:
        best = min(valid, key=lambda c: c[2])
        return PsmIKSolution(np.clip(best[5], LOWER, UPPER), best[3], best[4], True, "", iterations)
    exact = [c for c in scored if not c[1]]
    if exact:
        best = min(exact, key=lambda c: c[0])
        msg = "no IK branch within the joint limits (" + _limit_message(best[5]) + ")"
    else:
        best = min(scored, key=lambda c: (c[3], c[4]))
        msg = f"IK did not converge (residual {best[3] * 1e3:.3g} mm, {math.degrees(best[4]):.3g} deg)"
    return PsmIKSolution(best[5], best[3], best[4], False, msg, iterations)


def _limit_message(q: np.ndarray) -> str:
    names = [r.name for r in PSM_DH]
    parts = []
    for n, v, lo, hi in zip(names, q, LOWER, UPPER):
        if not lo - 1e-9 <= v <= hi + 1e-9:
            unit = "m" if n == "insertion" else "rad"
            parts.append(f"{n} would be {v:.4g} {unit}, limits [{lo:.4g}, {hi:.4g}]")
    return "; ".join(parts)


def _least_squares(T_rcm_tip: np.ndarray, q_seed: np.ndarray) -> tuple[np.ndarray, int]:
    from scipy.optimize import least_squares

    R_t, p_t = T_rcm_tip[:3, :3], T_rcm_tip[:3, 3]

    def residual(q):
        T = fk_rcm_tip(q)
        # 0.01 m per rad makes a 0.1 mm error weigh like ~0.6 deg
        return np.concatenate([T[:3, 3] - p_t, 0.01 * log_rotation(R_t.T @ T[:3, :3])])

    x0 = np.clip(q_seed, LOWER + 1e-6, UPPER - 1e-6)
    sol = least_squares(residual, x0, bounds=(LOWER, UPPER), xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
    return sol.x, int(sol.nfev)
