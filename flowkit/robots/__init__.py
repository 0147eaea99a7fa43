"""Robot adapters: one folder per embodiment (``dvrk/``, ``lapsurgie/``), a shared :class:`Robot` interface
and a registry by name.

>>> from flowkit.robots import get_robot
>>> robot = get_robot("dvrk")                      # no simulator needed
>>> robot.features.arm_names
('psm1', 'psm2')
>>> T = robot.arm("psm1").tip_pose()               # (4, 4) T_world_tip
>>> robot.arm("psm1").move_to(T)                   # through the embodiment's IK

See docs/robots.md for frames, the DH table and how to add a robot.
"""

from flowkit.robots.base import (
    Arm,
    ArmFeatures,
    IKResult,
    JointFeature,
    Robot,
    RobotFeatures,
    UnreachableTargetError,
)
from flowkit.robots.registry import available_robots, get_robot, register_robot, robot_class, robot_features
from flowkit.robots.transforms import Pose

__all__ = [
    "Arm",
    "ArmFeatures",
    "IKResult",
    "JointFeature",
    "Pose",
    "Robot",
    "RobotFeatures",
    "UnreachableTargetError",
    "available_robots",
    "get_robot",
    "register_robot",
    "robot_class",
    "robot_features",
]
