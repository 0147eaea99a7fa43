"""dVRK adapter: PSM kinematics (modified DH), ECM camera holder, generated URDF. Registered as ``dvrk``."""

from flowkit.robots.dvrk.configuration_dvrk import DvrkConfig, EcmConfig, PsmConfig
from flowkit.robots.dvrk.robot_dvrk import DvrkRobot, PsmArm

__all__ = ["DvrkConfig", "DvrkRobot", "EcmConfig", "PsmArm", "PsmConfig"]
