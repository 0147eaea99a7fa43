"""The dVRK adapter: two PSMs with large needle drivers and the ECM holding the stereo endoscope."""

from __future__ import annotations

import numpy as np

from flowkit.robots.base import Arm, ArmFeatures, IKResult, JointFeature, Robot
from flowkit.robots.dvrk.configuration_dvrk import (
    PSM_JOINT_NAMES,
    PSM_LOWER,
    PSM_UPPER,
    DvrkConfig,
    PsmConfig,
)
from flowkit.robots.dvrk.kinematics_ecm import ecm_rcm_cam
from flowkit.robots.dvrk.kinematics_psm import fk_rcm_tip, ik_rcm_tip, shaft_direction_rcm
from flowkit.robots.dvrk.urdf_psm import psm_urdf
from flowkit.robots.registry import register_robot
from flowkit.robots.transforms import invert


def psm_features(name: str, cfg: PsmConfig) -> ArmFeatures:
    """Static features of a PSM arm named ``name``."""
    joints = tuple(
        JointFeature(name=n, kind="prismatic" if n == "insertion" else "revolute", lower=lo, upper=hi)
        for n, lo, hi in zip(PSM_JOINT_NAMES, PSM_LOWER, PSM_UPPER)
    )
    return ArmFeatures(name=name, joints=joints, jaw_length_m=cfg.jaw_length_m,
                       jaw_closed_below_rad=cfg.jaw_closed_below_rad)


class PsmArm(Arm):
    """One PSM: the remote centre is mechanical (the DH base), so any joint vector keeps it.

    ``servo`` is the dVRK's precise joint-space controller: it goes to the exact IK solution, limited per
    step to ``max_joint_speed * control_dt_s`` (larger moves take several steps, the RCM always holds).
    """

    def __init__(self, name: str, cfg: PsmConfig, control_dt_s: float):
        self.cfg = cfg
        self.T_world_rcm = cfg.T_world_rcm.matrix()
        self._T_rcm_world = invert(self.T_world_rcm)
        self._max_step = np.array(cfg.max_joint_speed) * control_dt_s
        super().__init__(psm_features(name, cfg), q_home=np.array(cfg.q_home), jaw_home_rad=cfg.jaw_home_rad,
                         jaw_open_rad=cfg.jaw_open_rad, jaw_closed_rad=cfg.jaw_closed_rad)

    def forward_tip(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_tip = T_world_rcm @ FK_DH(q) @ R_6_tip."""
        return self.T_world_rcm @ fk_rcm_tip(np.asarray(q, float))

    def solve_ik(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Closed-form RCM IK over every branch; the in-limit branch nearest ``q_seed`` wins."""
        seed = self._q if q_seed is None else np.asarray(q_seed, float)
        s = ik_rcm_tip(self._T_rcm_world @ np.asarray(T_world_tip, float), seed)
        return IKResult(q=s.q, position_error_m=s.position_error_m, rotation_error_rad=s.rotation_error_rad,
                        success=s.success, message=s.message, iterations=s.iterations)

    def remote_center_world(self) -> np.ndarray:
        """(3,) world position of the RCM (the DH base origin)."""
        return self.T_world_rcm[:3, 3].copy()

    def shaft_axis_world(self, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Shaft line: (the RCM, unit direction toward the tip), world frame."""
        q = self._q if q is None else np.asarray(q, float)
        return self.remote_center_world(), self.T_world_rcm[:3, :3] @ shaft_direction_rcm(q[0], q[1])

    def _servo_step(self, T_world_tip: np.ndarray) -> np.ndarray:
        target = self._solve_or_raise(T_world_tip).q
        dq = target - self._q
        scale = float(np.max(np.abs(dq) / self._max_step))
        return target if scale <= 1.0 else self._q + dq / scale

    def _urdf_joint_positions(self, q: np.ndarray, jaw_rad: float) -> dict[str, float]:
        out = {n: float(v) for n, v in zip(PSM_JOINT_NAMES[:6], q)}
        out["jaw_a"] = out["jaw_b"] = 0.5 * jaw_rad
        return out


@register_robot
class DvrkRobot(Robot):
    """da Vinci Research Kit: PSM1 and PSM2 (or one of them) and an ECM-held stereo endoscope."""

    name = "dvrk"
    config_class = DvrkConfig

    def __init__(self, config: DvrkConfig):
        super().__init__(config)
        for arm_name in config.arms:
            self._arms[arm_name] = PsmArm(arm_name, getattr(config, arm_name), config.control_dt_s)

    @property
    def control_dt_s(self) -> float:
        """Duration of one servo step (s)."""
        return self.config.control_dt_s

    def camera_pose(self) -> np.ndarray:
        """(4, 4) T_world_cam of the ECM-held endoscope (OpenCV axes)."""
        e = self.config.ecm
        return e.T_world_rcm.matrix() @ ecm_rcm_cam(e.yaw_rad, e.pitch_rad, e.insertion_m, e.roll_rad)

    def _connect_bodies(self, client_id: int) -> None:
        from flowkit.robots.pybullet_binding import PybulletBody

        for arm in self._arms.values():
            body = PybulletBody(client_id, psm_urdf(arm.features.jaw_length_m, arm.name), arm.T_world_rcm,
                                label=arm.name)
            arm._attach(body)
