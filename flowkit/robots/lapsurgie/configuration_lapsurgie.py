"""Configuration of the LapSurgie adapter: a humanoid torso (in the spirit of a Unitree G1, two 7-DoF arms)
holding two straight wristed laparoscopic instruments through fixed trocar ports, plus a fixed endoscope.

Default layout (world z up, workspace around the origin): the humanoid stands 0.45 m behind the workspace
(-y), facing +y; the ports sit on the abdominal wall 0.12 m above the workspace. The base configuration
and the port placement differ from the dVRK's on purpose (cross-platform transfer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flowkit.errors import ConfigError
from flowkit.robots.transforms import Pose

ARM_JOINT_NAMES = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
                   "wrist_yaw")
INSTRUMENT_JOINT_NAMES = ("instrument_pitch", "instrument_yaw", "jaw")
# Right-arm limits (rad); the left arm mirrors shoulder_roll, shoulder_yaw, wrist_roll and wrist_yaw.
ARM_LOWER_RIGHT = (-3.09, -2.25, -2.62, 0.0, -1.97, -1.61, -1.61)
ARM_UPPER_RIGHT = (2.67, 1.59, 2.62, 2.6, 1.97, 1.61, 1.61)
MIRRORED = (False, True, True, False, True, False, True)

CAMERA_VIEWS: dict[str, Pose] = {
    # close to the dVRK training viewpoint
    "standard": Pose.camera_look_at((0.0, -0.075, 0.095), (0.0, 0.0, 0.0)),
    # a more extreme side view with more object self-occlusion
    "oblique": Pose.camera_look_at((0.10, 0.03, 0.055), (0.0, 0.0, 0.0)),
}
"""Calibrated endoscope poses T_world_cam (OpenCV axes) of the two evaluation viewpoints."""


@dataclass(frozen=True, kw_only=True)
class InstrumentConfig:
    """A straight wristed laparoscopic instrument (bipolar forceps / needle driver), frames in docs/robots.md.

    The hand holds the grip; the shaft starts ``grip_to_shaft_m`` beyond the grip and ends at the wrist
    pitch axis; the wrist yaw axis (= jaw hinge) is ``wrist_link_m`` further.
    """

    shaft_length_m: float = 0.35
    grip_to_shaft_m: float = 0.05
    wrist_link_m: float = 0.008
    jaw_length_m: float = 0.012
    wrist_limit_rad: float = 1.396
    """Symmetric limit of the instrument's wrist pitch and yaw (rad)."""
    jaw_limits_rad: tuple[float, float] = (-0.349, 1.396)
    min_insertion_m: float = 0.03
    """Smallest port-to-wrist distance: the wrist must stay this far inside the port (m)."""

    def __post_init__(self) -> None:
        for f in ("shaft_length_m", "grip_to_shaft_m", "wrist_link_m", "jaw_length_m", "min_insertion_m"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"InstrumentConfig.{f} must be a positive length in metres, got {v}")
        if self.min_insertion_m >= self.shaft_length_m:
            raise ConfigError(f"InstrumentConfig.min_insertion_m {self.min_insertion_m} must be below "
                              f"shaft_length_m {self.shaft_length_m}")
        if not 0 < self.wrist_limit_rad <= math.pi / 2:
            raise ConfigError(f"InstrumentConfig.wrist_limit_rad = {self.wrist_limit_rad} must be in (0, pi/2]")
        lo, hi = self.jaw_limits_rad
        if not lo < 0.0 < hi:
            raise ConfigError(f"InstrumentConfig.jaw_limits_rad = {self.jaw_limits_rad} must bracket 0")

    @property
    def grip_to_wrist_m(self) -> float:
        """Distance from the grip (hand) to the wrist pitch axis along the shaft (m)."""
        return self.grip_to_shaft_m + self.shaft_length_m


@dataclass(frozen=True, kw_only=True)
class LapArmConfig:
    """One humanoid arm and the port its instrument passes through."""

    side: str
    """'right' or 'left' (mirrors the shoulder offset and the joint limits)."""
    port_world_m: tuple[float, float, float]
    """Trocar port (the remote centre by constraint) in the world (m)."""
    home_tip_world_m: tuple[float, float, float]
    """Home tool-tip position in the world (m); the home jaws point from the port toward it."""
    q_rest: tuple[float, ...] = (0.24, 0.0, 0.0, 1.29, 0.0, 0.26, 0.0)
    """Rest posture of the 7 arm joints (rad, right-arm signs): IK seed and null-space attractor."""
    jaw_open_rad: float = 0.9
    jaw_closed_rad: float = 0.0
    jaw_closed_below_rad: float = 0.1

    def __post_init__(self) -> None:
        if self.side not in ("right", "left"):
            raise ConfigError(f"LapArmConfig.side must be 'right' or 'left', got {self.side!r}")
        for f in ("port_world_m", "home_tip_world_m"):
            v = getattr(self, f)
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ConfigError(f"LapArmConfig.{f} must be 3 finite numbers (metres), got {v!r}")
        if len(self.q_rest) != 7:
            raise ConfigError(f"LapArmConfig.q_rest needs 7 joint values {ARM_JOINT_NAMES}, got {len(self.q_rest)}")
        for n, v, lo, hi in zip(ARM_JOINT_NAMES, self.q_rest, ARM_LOWER_RIGHT, ARM_UPPER_RIGHT):
            if not lo <= v <= hi:
                raise ConfigError(f"LapArmConfig.q_rest: {n} = {v} rad is outside [{lo}, {hi}] (right-arm signs)")


def _right() -> LapArmConfig:
    return LapArmConfig(side="right", port_world_m=(0.07, -0.12, 0.12), home_tip_world_m=(0.02, -0.01, 0.03))


def _left() -> LapArmConfig:
    return LapArmConfig(side="left", port_world_m=(-0.07, -0.12, 0.12), home_tip_world_m=(-0.02, -0.01, 0.03))


@dataclass(frozen=True, kw_only=True)
class LapSurgieConfig:
    """LapSurgie: the humanoid, its instruments and its imprecise controller.

    ``servo`` runs a first-order lag on the commanded tool-tip pose (time constant ``lag_time_constant_s``),
    then adds a static world-frame bias ``tracking_bias_m`` and Gaussian position noise
    ``noise_std_mm`` (per axis) drawn from a generator seeded with ``seed`` (arm i uses ``seed + i``).
    ``move_to`` stays exact.
    """

    arms: tuple[str, ...] = ("right", "left")
    T_world_torso: Pose = field(default_factory=lambda: Pose(
        position_m=(0.0, -0.45, 0.25), quat_xyzw=(0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))))
    """Torso (pelvis) frame in the world: x forward, y left, z up; the default faces +y."""
    shoulder_offset_m: tuple[float, float, float] = (0.0, 0.15, 0.38)
    """Left shoulder centre in the torso frame (the right one mirrors y)."""
    upper_arm_m: float = 0.21
    forearm_m: float = 0.21
    wrist_to_grip_m: float = 0.07
    """From the wrist centre to the grip point along the hand (m)."""
    right: LapArmConfig = field(default_factory=_right)
    left: LapArmConfig = field(default_factory=_left)
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    T_world_cam: Pose = field(default_factory=lambda: CAMERA_VIEWS["standard"])
    """Endoscope pose (OpenCV axes); ``CAMERA_VIEWS`` holds the two calibrated viewpoints."""
    control_dt_s: float = 0.02
    tracking_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lag_time_constant_s: float = 0.0
    noise_std_mm: float = 0.0
    seed: int = 0
    ik_max_iterations: int = 200

    def __post_init__(self) -> None:
        if not self.arms or len(set(self.arms)) != len(self.arms) or not set(self.arms) <= {"right", "left"}:
            raise ConfigError(f"LapSurgieConfig.arms must be one or two distinct of ('right', 'left'), got {self.arms}")
        if self.right.side != "right" or self.left.side != "left":
            raise ConfigError("LapSurgieConfig.right / .left must have side='right' / side='left'")
        for f in ("upper_arm_m", "forearm_m", "wrist_to_grip_m"):
            if not 0.01 <= getattr(self, f) <= 1.0:
                raise ConfigError(f"LapSurgieConfig.{f} = {getattr(self, f)} m is outside [0.01, 1]")
        if not 0.0 < self.control_dt_s <= 1.0:
            raise ConfigError(f"LapSurgieConfig.control_dt_s = {self.control_dt_s} s must be in (0, 1]")
        if not (math.isfinite(self.lag_time_constant_s) and self.lag_time_constant_s >= 0):
            raise ConfigError(f"LapSurgieConfig.lag_time_constant_s = {self.lag_time_constant_s} s must be >= 0 "
                              "(0 disables the lag)")
        if not (math.isfinite(self.noise_std_mm) and self.noise_std_mm >= 0):
            raise ConfigError(f"LapSurgieConfig.noise_std_mm = {self.noise_std_mm} must be >= 0")
        if len(self.tracking_bias_m) != 3 or not all(math.isfinite(v) and abs(v) < 0.05
                                                     for v in self.tracking_bias_m):
            raise ConfigError(f"LapSurgieConfig.tracking_bias_m must be 3 numbers below 0.05 m, got "
                              f"{self.tracking_bias_m}")
        if self.ik_max_iterations < 10:
            raise ConfigError(f"LapSurgieConfig.ik_max_iterations = {self.ik_max_iterations} must be >= 10")
