"""ECM (endoscope camera manipulator) as a remote-centre camera holder: T_world_cam in pure numpy.

The ECM shares the PSM's outer kinematic structure: yaw and pitch about the RCM, then insertion along
the shaft (the first three rows of the modified-DH table with the insertion offset removed), then a roll
about the shaft. The camera looks along the shaft (0-degree endoscope).
"""

from __future__ import annotations

import numpy as np

from flowkit.robots.dvrk.kinematics_psm import PSM_DH, dh_matrix
from flowkit.robots.transforms import rot_z


def _T_rcm_shaft(yaw_rad: float, pitch_rad: float, insertion_m: float) -> np.ndarray:
    r1, r2, r3 = PSM_DH[:3]
    return (dh_matrix(r1.alpha, r1.a, yaw_rad + r1.offset, r1.d)
            @ dh_matrix(r2.alpha, r2.a, pitch_rad + r2.offset, r2.d)
            @ dh_matrix(r3.alpha, r3.a, r3.theta, insertion_m))


# At zero joints the camera axes are (x_rcm, -y_rcm, -z_rcm): z looks along the shaft (-z_rcm) and the
# image is upright for a Pose.look_at RCM frame whose +y is "up".
_R_CAM_AT_ZERO = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
_R_SHAFT_CAM = _T_rcm_shaft(0.0, 0.0, 0.0)[:3, :3].T @ _R_CAM_AT_ZERO


def ecm_rcm_cam(yaw_rad: float, pitch_rad: float, insertion_m: float, roll_rad: float) -> np.ndarray:
    """(4, 4) T_rcm_cam: camera (OpenCV axes) at ``insertion_m`` along the shaft from the RCM."""
    T = _T_rcm_shaft(yaw_rad, pitch_rad, insertion_m) @ rot_z(roll_rad)
    T[:3, :3] = T[:3, :3] @ _R_SHAFT_CAM
    return T
