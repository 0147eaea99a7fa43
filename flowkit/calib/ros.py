"""ROS ``sensor_msgs/CameraInfo`` fields, independent of how they were read (YAML file or MCAP message)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class CameraInfoFields:
    """One camera's ``sensor_msgs/CameraInfo``, as read from a ``camera_info`` YAML or an MCAP message.

    ``K``: (3, 3) intrinsics, pixels. ``D``: (n,) distortion (``distortion_model`` says which).
    ``R``: (3, 3) rectification rotation. ``P``: (3, 4) projection of the rectified camera; for the right
    camera of a stereo pair ``P[0, 3] = -fx' * baseline_m``. ``source`` names where it was read
    (file path, or ``file.mcap:/topic``) so that errors can point at it.
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray
    distortion_model: str = "plumb_bob"
    frame_id: str = ""
    source: str = "<memory>"
