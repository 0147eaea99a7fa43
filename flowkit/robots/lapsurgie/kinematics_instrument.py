"""A straight wristed laparoscopic instrument through a fixed trocar port, in pure numpy.

Instrument frames (all right-handed):

* ``grip``: where the hand holds it; z along the shaft toward the tip. The shaft spans
  z in [grip_to_shaft_m, grip_to_wrist_m]; the wrist pitch axis is the grip x axis at z = grip_to_wrist_m.
* ``tip``: ``T_grip_tip = TransZ(grip_to_wrist) RotX(pitch) TransZ(wrist_link) RotZ(pi/2) RotX(yaw)``: origin
  at the jaw pivot, x the jaw hinge (= wrist yaw axis), z along the jaws (the shared tip convention).

The port is a remote centre *by constraint*: :func:`port_constrained_solutions` finds, for a desired tip
pose, every instrument pose whose shaft line passes exactly through the port (shaft direction, insertion
depth, wrist angles, and the grip pose the arm must reach).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowkit.robots.lapsurgie.configuration_lapsurgie import InstrumentConfig
from flowkit.robots.transforms import make_T, rot_x, rot_z, trans


def grip_tip(pitch_rad: float, yaw_rad: float, inst: InstrumentConfig) -> np.ndarray:
    """(4, 4) T_grip_tip for the instrument's wrist angles."""
    return (trans(z=inst.grip_to_wrist_m) @ rot_x(pitch_rad) @ trans(z=inst.wrist_link_m) @ rot_z(math.pi / 2)
            @ rot_x(yaw_rad))


@dataclass(frozen=True)
class InstrumentSolution:
    """One instrument pose reaching a tip target with the shaft through the port.

    ``T_ref_grip`` (4, 4) in the same frame as the target; ``insertion_m``: port-to-wrist-pitch distance;
    ``problem``: '' when within the instrument's limits, else what is violated.
    """

    T_ref_grip: np.ndarray
    pitch_rad: float
    yaw_rad: float
    insertion_m: float
    problem: str


def port_constrained_solutions(T_ref_tip: np.ndarray, port_ref: np.ndarray,
                               inst: InstrumentConfig) -> list[InstrumentSolution]:
    """The (up to two) instrument poses whose tip is ``T_ref_tip`` and whose shaft passes through ``port_ref``.

    Geometry: the pitch axis is normal to the plane holding the port, the shaft, the wrist link and the
    yaw axis, so it is parallel to (p - port) x hinge; its two signs give two solutions. Empty when the
    hinge axis points at the port (degenerate) or the tip sits at the port.
    """
    p, h, z_tip = T_ref_tip[:3, 3], T_ref_tip[:3, 0], T_ref_tip[:3, 2]
    c = np.asarray(port_ref, float)
    n = np.cross(p - c, h)
    if np.linalg.norm(n) < 1e-12:
        return []
    n /= np.linalg.norm(n)
    out = []
    for s in (1.0, -1.0):
        px = s * n  # pitch axis = grip x
        pz = np.cross(px, h)  # wrist-link direction (P.z); P.y = hinge
        w = p - inst.wrist_link_m * pz  # wrist pitch point, on the shaft
        depth = float(np.linalg.norm(w - c))
        if depth < 1e-9:
            continue
        sz = (w - c) / depth
        sy = np.cross(sz, px)
        pitch = math.atan2(-(pz @ sy), pz @ sz)
        yaw = math.atan2(z_tip @ px, z_tip @ pz)
        T_grip = make_T(np.column_stack([px, sy, sz]), w - inst.grip_to_wrist_m * sz)
        problems = []
        if not inst.min_insertion_m <= depth <= inst.shaft_length_m:
            problems.append(f"insertion depth {depth * 1e3:.1f} mm outside [{inst.min_insertion_m * 1e3:.0f}, "
                            f"{inst.shaft_length_m * 1e3:.0f}] mm")
        for nm, v in (("instrument_pitch", pitch), ("instrument_yaw", yaw)):
            if abs(v) > inst.wrist_limit_rad + 1e-9:
                problems.append(f"{nm} {v:.3f} rad outside +-{inst.wrist_limit_rad:.3f}")
        out.append(InstrumentSolution(T_grip, pitch, yaw, depth, "; ".join(problems)))
    return out


def distance_point_to_line(point: np.ndarray, line_point: np.ndarray, line_dir: np.ndarray) -> float:
    """Distance (m) from ``point`` (3,) to the line through ``line_point`` along unit ``line_dir``."""
    v = np.asarray(point, float) - np.asarray(line_point, float)
    return float(np.linalg.norm(v - (v @ line_dir) * line_dir))
