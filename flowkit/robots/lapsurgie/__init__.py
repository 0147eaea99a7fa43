"""LapSurgie adapter: humanoid arms (DLS IK) holding wristed instruments through trocar ports (remote centre by
constraint), a fixed endoscope and an imprecise controller. Registered as ``lapsurgie``."""

from flowkit.robots.lapsurgie.configuration_lapsurgie import (
    CAMERA_VIEWS,
    InstrumentConfig,
    LapArmConfig,
    LapSurgieConfig,
)
from flowkit.robots.lapsurgie.robot_lapsurgie import LapArm, LapSurgieRobot

__all__ = ["CAMERA_VIEWS", "InstrumentConfig", "LapArm", "LapArmConfig", "LapSurgieConfig", "LapSurgieRobot"]
