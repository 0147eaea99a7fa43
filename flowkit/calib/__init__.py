"""flowkit.calib: stereo calibration (``StereoCalibration``), its loaders, and rectification.

Typical use::

    calib = load_calibration(Path("calib.yaml"))
    calib.check_image_size(width, height, what="left video")
    rect = compute_rectification(calib)
    left_r, right_r = rect.rectify(left, right)
    depth_m = rect.depth_from_disparity(disparity_px)

Frames, units and the accepted file formats are described in ``docs/calibration.md``.
"""

from flowkit.calib.adapt import adapt_calibration, fit_calibration
from flowkit.calib.loaders import (
    from_camera_info,
    load_calibration,
    load_flowkit_json,
    load_opencv,
    load_ros_camera_info_pair,
    load_sksurgery,
)
from flowkit.calib.rectify import Rectification, clear_rectification_cache, compute_rectification
from flowkit.calib.ros import CameraInfoFields
from flowkit.calib.stereo import (
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    CalibrationWarning,
    StereoCalibration,
)

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "CalibrationWarning",
    "CameraInfoFields",
    "Rectification",
    "StereoCalibration",
    "adapt_calibration",
    "clear_rectification_cache",
    "compute_rectification",
    "fit_calibration",
    "from_camera_info",
    "load_calibration",
    "load_flowkit_json",
    "load_opencv",
    "load_ros_camera_info_pair",
    "load_sksurgery",
]
