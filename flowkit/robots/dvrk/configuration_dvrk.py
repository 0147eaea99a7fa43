"""Configuration of the dVRK adapter: two PSMs (large needle driver) and the ECM holding the endoscope.

Default layout (world z up, the workspace around the world origin): the ECM's remote centre sits behind
and above the workspace looking at the origin; PSM1 (the surgeon's right hand, +x in the image) and PSM2
enter from either side. Every field can be overridden: ``get_robot("dvrk", psm1=PsmConfig(...))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flowkit.errors import ConfigError
from flowkit.robots.transforms import Pose

# Joint limits of the PSM (rad, insertion in m), from the dVRK modified-DH table (docs/robots.md).
PSM_JOINT_NAMES = ("outer_yaw", "outer_pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw")
PSM_LOWER = (-1.588, -0.925, 0.0, -4.538, -1.396, -1.396, -0.698)
PSM_UPPER = (1.588, 0.925, 0.24, 4.538, 1.396, 1.396, 1.396)


@dataclass(frozen=True, kw_only=True)
class PsmConfig:
    """One patient-side manipulator holding a large needle driver."""

    T_world_rcm: Pose
    """Remote centre of motion in the world; the shaft points along its -z at zero yaw/pitch."""
    q_home: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.16, 0.0, 0.0, 0.0)
    """Home joints (yaw, pitch rad; insertion m; roll, wrist pitch, wrist yaw rad)."""
    jaw_home_rad: float = 0.0
    jaw_open_rad: float = 1.0
    """Angle ``open()`` commands (rad)."""
    jaw_closed_rad: float = 0.0
    """Angle ``close()`` commands (rad); negative values squeeze."""
    jaw_closed_below_rad: float = 0.1
    """``jaw_closed`` is True below this angle (rad)."""
    jaw_length_m: float = 0.010
    """Pivot-to-tip length of one jaw branch (large needle driver: about 10 mm)."""
    max_joint_speed: tuple[float, float, float, float, float, float] = (1.5, 1.5, 0.2, 6.0, 6.0, 6.0)
    """Per-joint speed limit of ``servo`` (rad/s, insertion m/s)."""

    def __post_init__(self) -> None:
        if len(self.q_home) != 6:
            raise ConfigError(f"PsmConfig.q_home needs 6 values (yaw, pitch, insertion, roll, wrist pitch, "
                              f"wrist yaw), got {len(self.q_home)}")
        for name, v, lo, hi in zip(PSM_JOINT_NAMES, self.q_home, PSM_LOWER, PSM_UPPER):
            if not lo <= v <= hi:
                raise ConfigError(f"PsmConfig.q_home: {name} = {v} is outside its limits [{lo}, {hi}]")
        for fname in ("jaw_home_rad", "jaw_open_rad", "jaw_closed_rad"):
            v = getattr(self, fname)
            if not PSM_LOWER[6] <= v <= PSM_UPPER[6]:
                raise ConfigError(f"PsmConfig.{fname} = {v} rad is outside the jaw limits "
                                  f"[{PSM_LOWER[6]}, {PSM_UPPER[6]}]")
        if not 0.001 <= self.jaw_length_m <= 0.05:
            raise ConfigError(f"PsmConfig.jaw_length_m = {self.jaw_length_m} m is implausible; use 0.001-0.05")
        if len(self.max_joint_speed) != 6 or not all(v > 0 and math.isfinite(v) for v in self.max_joint_speed):
            raise ConfigError(f"PsmConfig.max_joint_speed must be 6 positive numbers, got {self.max_joint_speed}")


@dataclass(frozen=True, kw_only=True)
class EcmConfig:
    """The endoscope camera manipulator: a remote-centre camera holder (yaw, pitch, insertion, roll).

    The camera (OpenCV axes) looks along the endoscope shaft; at zero yaw/pitch/roll its x axis is the
    RCM frame's x and its z axis the RCM frame's -z, so a ``Pose.look_at`` RCM frame gives an upright image.
    """

    T_world_rcm: Pose
    yaw_rad: float = 0.0
    pitch_rad: float = 0.0
    insertion_m: float = 0.136
    """Distance from the remote centre to the camera along the shaft (m)."""
    roll_rad: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.insertion_m <= 0.3:
            raise ConfigError(f"EcmConfig.insertion_m = {self.insertion_m} m is outside [0, 0.3]")
        if abs(self.yaw_rad) > 1.6 or abs(self.pitch_rad) > 1.2:
            raise ConfigError(f"EcmConfig: yaw_rad {self.yaw_rad} / pitch_rad {self.pitch_rad} outside "
                              "[-1.6, 1.6] / [-1.2, 1.2] rad")


def _default_psm1() -> PsmConfig:
    return PsmConfig(T_world_rcm=Pose.look_at((0.11, -0.06, 0.14), (0.0, 0.0, 0.0)))


def _default_psm2() -> PsmConfig:
    return PsmConfig(T_world_rcm=Pose.look_at((-0.11, -0.06, 0.14), (0.0, 0.0, 0.0)))


def _default_ecm() -> EcmConfig:
    return EcmConfig(T_world_rcm=Pose.look_at((0.0, -0.16, 0.20), (0.0, 0.0, 0.0)))


@dataclass(frozen=True, kw_only=True)
class DvrkConfig:
    """The dVRK: ``arms`` names which PSMs are active (one or two of 'psm1', 'psm2')."""

    arms: tuple[str, ...] = ("psm1", "psm2")
    psm1: PsmConfig = field(default_factory=_default_psm1)
    psm2: PsmConfig = field(default_factory=_default_psm2)
    ecm: EcmConfig = field(default_factory=_default_ecm)
    control_dt_s: float = 0.02
    """Duration of one servo step (s)."""

    def __post_init__(self) -> None:
        if not self.arms or len(set(self.arms)) != len(self.arms) or not set(self.arms) <= {"psm1", "psm2"}:
            raise ConfigError(f"DvrkConfig.arms must be one or two distinct of ('psm1', 'psm2'), got {self.arms}")
        if not 0.0 < self.control_dt_s <= 1.0:
            raise ConfigError(f"DvrkConfig.control_dt_s = {self.control_dt_s} s must be in (0, 1]")
