"""The LapSurgie adapter: a humanoid holding two wristed laparoscopic instruments through trocar ports."""

from __future__ import annotations

import math

import numpy as np

from flowkit.errors import ConfigError
from flowkit.robots.base import Arm, ArmFeatures, IKResult, JointFeature, Robot
from flowkit.robots.kinematic_tree import KinematicTree
from flowkit.robots.lapsurgie.configuration_lapsurgie import (
    ARM_JOINT_NAMES,
    INSTRUMENT_JOINT_NAMES,
    LapArmConfig,
    LapSurgieConfig,
)
from flowkit.robots.lapsurgie.controller_lapsurgie import ImpreciseTracker
from flowkit.robots.lapsurgie.kinematics_arm import arm_limits, arm_tree, dls_ik, torso_shapes
from flowkit.robots.lapsurgie.kinematics_instrument import grip_tip, port_constrained_solutions
from flowkit.robots.registry import register_robot
from flowkit.robots.transforms import invert, make_T, pose_error


def lap_arm_features(name: str, cfg: LapSurgieConfig, arm_cfg: LapArmConfig) -> ArmFeatures:
    """Static features of one LapSurgie arm: 7 arm joints, instrument pitch/yaw, jaw."""
    lo, hi = arm_limits(arm_cfg.side)
    inst = cfg.instrument
    joints = tuple(JointFeature(name=n, kind="revolute", lower=float(a), upper=float(b))
                   for n, a, b in zip(ARM_JOINT_NAMES, lo, hi))
    joints += tuple(JointFeature(name=n, kind="revolute", lower=-inst.wrist_limit_rad, upper=inst.wrist_limit_rad)
                    for n in INSTRUMENT_JOINT_NAMES[:2])
    joints += (JointFeature(name="jaw", kind="revolute", lower=inst.jaw_limits_rad[0], upper=inst.jaw_limits_rad[1]),)
    return ArmFeatures(name=name, joints=joints, jaw_length_m=inst.jaw_length_m,
                       jaw_closed_below_rad=arm_cfg.jaw_closed_below_rad)


def home_tip_pose(arm_cfg: LapArmConfig) -> np.ndarray:
    """(4, 4) T_world_tip at ``home_tip_world_m``, jaws pointing from the port to it, hinge (x) toward up."""
    port, tip = np.array(arm_cfg.port_world_m), np.array(arm_cfg.home_tip_world_m)
    z = (tip - port) / np.linalg.norm(tip - port)
    up = np.array([0.0, 0.0, 1.0])
    x = up - (up @ z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    return make_T(np.column_stack([x, np.cross(z, x), z]), tip)


class LapArm(Arm):
    """One humanoid arm + instrument. The port is a remote centre by constraint: the IK first places the
    instrument (shaft through the port, insertion, wrist angles), then solves the 7-DoF arm to its grip by
    damped least squares. ``servo`` passes the command through :class:`ImpreciseTracker` first."""

    def __init__(self, name: str, cfg: LapSurgieConfig, arm_cfg: LapArmConfig, index: int):
        self.cfg, self.arm_cfg = cfg, arm_cfg
        self.tree: KinematicTree = arm_tree(cfg, arm_cfg.side)
        self.T_world_torso = cfg.T_world_torso.matrix()
        self._T_torso_world = invert(self.T_world_torso)
        self.port_world = np.array(arm_cfg.port_world_m)
        self._port_torso = self._T_torso_world[:3, :3] @ self.port_world + self._T_torso_world[:3, 3]
        self._lower, self._upper = arm_limits(arm_cfg.side)
        self._q_rest = np.array(arm_cfg.q_rest)
        self.tracker = ImpreciseTracker(dt_s=cfg.control_dt_s, lag_time_constant_s=cfg.lag_time_constant_s,
                                        bias_m=np.array(cfg.tracking_bias_m), noise_std_m=cfg.noise_std_mm * 1e-3,
                                        seed=cfg.seed + index)
        self._q = np.concatenate([self._q_rest, [0.0, 0.0]])  # seed for the home solve below
        T_home = home_tip_pose(arm_cfg)
        res = self.solve_ik(T_home)
        if not res.success:
            raise ConfigError(f"LapSurgie arm {name}: home_tip_world_m {arm_cfg.home_tip_world_m} is unreachable "
                              f"through port_world_m {arm_cfg.port_world_m} ({res.message}); move it closer "
                              "to the port axis or adjust q_rest")
        super().__init__(lap_arm_features(name, cfg, arm_cfg), q_home=res.q, jaw_home_rad=0.0,
                         jaw_open_rad=arm_cfg.jaw_open_rad, jaw_closed_rad=arm_cfg.jaw_closed_rad)
        self.tracker.reset(self.tip_pose())

    def _q_by_name(self, q: np.ndarray) -> dict[str, float]:
        return dict(zip(ARM_JOINT_NAMES + INSTRUMENT_JOINT_NAMES[:2], (float(v) for v in q)))

    def forward_tip(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_tip for the 9 joints (7 arm + instrument pitch, yaw)."""
        return self.T_world_torso @ self.tree.forward(self._q_by_name(q))["tip"]

    def shaft_axis_world(self, q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Shaft line: (grip point, unit shaft direction toward the tip), world frame, from the arm's FK."""
        q = self._q if q is None else np.asarray(q, float)
        T = self.T_world_torso @ self.tree.forward(self._q_by_name(q))["grip"]
        return T[:3, 3], T[:3, 2]

    def remote_center_world(self) -> np.ndarray:
        """(3,) the trocar port in the world."""
        return self.port_world.copy()

    def solve_ik(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> IKResult:
        """Port-constrained instrument placement, then DLS arm IK to the grip (seeded with ``q_seed`` then
        ``q_rest``); the solution needing the least joint motion from the seed wins."""
        seed = (self._q if q_seed is None else np.asarray(q_seed, float))[:7]
        T_torso_tip = self._T_torso_world @ np.asarray(T_world_tip, float)
        sols = port_constrained_solutions(T_torso_tip, self._port_torso, self.cfg.instrument)
        problems = [s.problem for s in sols if s.problem]
        sols = [s for s in sols if not s.problem]
        if not sols:
            msg = "; ".join(problems) if problems else "the jaw hinge axis points at the port (degenerate)"
            return IKResult(q=np.concatenate([seed, [0.0, 0.0]]), position_error_m=math.inf,
                            rotation_error_rad=math.inf, success=False, message=f"instrument: {msg}")
        # closest shaft roll first: the current grip x axis vs the candidate's
        T_grip_now = self.tree.forward(self._q_by_name(np.concatenate([seed, [0.0, 0.0]])))["grip"]
        sols.sort(key=lambda s: -float(T_grip_now[:3, 0] @ s.T_ref_grip[:3, 0]))
        best, total_iter, worst = None, 0, None
        seeds = [seed] if np.allclose(seed, self._q_rest) else [seed, self._q_rest]
        for s0 in seeds:
            for s in sols:
                r = dls_ik(self.tree, "grip", s.T_ref_grip, s0, self._lower, self._upper, self._q_rest,
                           max_iter=self.cfg.ik_max_iterations)
                total_iter += r.iterations
                if r.success:
                    cost = float(np.sum((r.q - seed) ** 2))
                    if best is None or cost < best[0]:
                        best = (cost, np.concatenate([r.q, [s.pitch_rad, s.yaw_rad]]))
                elif worst is None or r.position_error_m < worst[0].position_error_m:
                    worst = (r, s)
            if best is not None:
                break
        if best is None:
            worst, worst_sol = worst
            at_limit = [n for n, v, lo, hi in zip(ARM_JOINT_NAMES, worst.q, self._lower, self._upper)
                        if v <= lo + 1e-6 or v >= hi - 1e-6]
            lim = f"; joints at their limits: {at_limit}" if at_limit else ""
            # q: the arm's best effort (within its limits) with that instrument solution's wrist angles.
            return IKResult(q=np.concatenate([worst.q, [worst_sol.pitch_rad, worst_sol.yaw_rad]]),
                            position_error_m=worst.position_error_m,
                            rotation_error_rad=worst.rotation_error_rad, success=False,
                            message=f"arm cannot reach the instrument grip (residual "
                                    f"{worst.position_error_m * 1e3:.2f} mm, {math.degrees(worst.rotation_error_rad):.2f} "
                                    f"deg after {total_iter} iterations){lim}", iterations=total_iter)
        q = best[1]
        pe, re = pose_error(np.asarray(T_world_tip, float), self.forward_tip(q))
        ok = pe < 1e-6 and re < 1e-6
        return IKResult(q=q, position_error_m=pe, rotation_error_rad=re, success=ok,
                        message="" if ok else f"residual {pe * 1e3:.3g} mm too large", iterations=total_iter)

    def nearest_pose_within_limits(self, T_world_tip: np.ndarray, q_seed: np.ndarray | None = None) -> np.ndarray | None:
        """The tool-tip pose nearest ``T_world_tip`` that the limits allow, for a target the IK refuses: the
        instrument's wrist angles clipped to their limits on each port-constrained placement that exceeds them
        with a fine insertion (the shaft through the port, the tip moved as little as possible), else the arm's
        best effort (base class). None when neither gives a pose."""
        T_torso_tip = self._T_torso_world @ np.asarray(T_world_tip, float)
        inst = self.cfg.instrument
        best, best_err = None, math.inf
        for s in port_constrained_solutions(T_torso_tip, self._port_torso, inst):
            if not s.problem or not inst.min_insertion_m <= s.insertion_m <= inst.shaft_length_m:
                continue  # within the wrist's limits (the arm is what fails) or a bad insertion: nothing to clip
            lim = inst.wrist_limit_rad
            T = self.T_world_torso @ s.T_ref_grip @ grip_tip(float(np.clip(s.pitch_rad, -lim, lim)),
                                                          float(np.clip(s.yaw_rad, -lim, lim)), inst)
            pe, re = pose_error(np.asarray(T_world_tip, float), T)
            if pe + re * 0.01 < best_err:
                best, best_err = T, pe + re * 0.01
        return best if best is not None else super().nearest_pose_within_limits(T_world_tip, q_seed)

    def _servo_step(self, T_world_tip: np.ndarray) -> np.ndarray:
        state = self.tracker.get_state()
        try:
            return self._solve_or_raise(self.tracker.step(T_world_tip)).q
        except Exception:
            self.tracker.set_state(state)  # a failed step leaves the controller untouched
            raise

    def _on_move_to(self, T_world_tip: np.ndarray) -> None:
        self.tracker.reset(T_world_tip)

    def _urdf_joint_positions(self, q: np.ndarray, jaw_rad: float) -> dict[str, float]:
        out = self._q_by_name(q)
        out["jaw_a"] = out["jaw_b"] = 0.5 * jaw_rad
        return out


@register_robot
class LapSurgieRobot(Robot):
    """LapSurgie: humanoid torso, right and left arms with laparoscopic instruments, fixed endoscope."""

    name = "lapsurgie"
    config_class = LapSurgieConfig

    def __init__(self, config: LapSurgieConfig):
        super().__init__(config)
        for i, arm_name in enumerate(config.arms):
            self._arms[arm_name] = LapArm(arm_name, config, getattr(config, arm_name), i)

    @property
    def control_dt_s(self) -> float:
        """Duration of one servo step (s)."""
        return self.config.control_dt_s

    def camera_pose(self) -> np.ndarray:
        """(4, 4) T_world_cam of the fixed endoscope (OpenCV axes)."""
        return self.config.T_world_cam.matrix()

    def _connect_bodies(self, client_id: int) -> None:
        from flowkit.robots.kinematic_tree import KinematicTree
        from flowkit.robots.pybullet_binding import PybulletBody, load_static_urdf

        torso = KinematicTree("torso", [], base_shapes=torso_shapes(self.config)).to_urdf("lapsurgie_torso")
        self._static_bodies.append(load_static_urdf(client_id, torso, self.config.T_world_torso.matrix(), "torso"))
        for arm in self._arms.values():
            arm._attach(PybulletBody(client_id, arm.tree.to_urdf(f"lapsurgie_{arm.name}"), arm.T_world_torso,
                                     label=arm.name))
