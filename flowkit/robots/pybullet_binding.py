"""The pybullet side of an arm: load a generated URDF, apply joint positions, read link poses.

Kept apart from the kinematics so those stay testable without pybullet. The robot's numpy state is the
source of truth; :meth:`PybulletBody.apply_joint_positions` mirrors it (reset + position motors that
hold it while the simulator steps).
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from flowkit.errors import FlowkitError
from flowkit.robots.transforms import make_T


class PybulletBody:
    """One fixed-base multibody loaded from URDF text into physics client ``client_id``."""

    def __init__(self, client_id: int, urdf_text: str, T_world_base: np.ndarray, *, motor_force_n: float = 50.0,
                 label: str = "robot"):
        import pybullet as p

        self._p = p
        self.client_id = int(client_id)
        self.label = label
        self.motor_force_n = float(motor_force_n)
        fd, path = tempfile.mkstemp(prefix=f"flowkit_{label}_", suffix=".urdf")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(urdf_text)
            quat = _quat_xyzw(T_world_base[:3, :3])
            try:
                self.body_id = p.loadURDF(path, basePosition=T_world_base[:3, 3].tolist(), baseOrientation=quat,
                                          useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                          physicsClientId=self.client_id)
            except p.error as e:
                raise FlowkitError(f"pybullet could not load the generated URDF of {label} into client "
                                   f"{client_id}: {e}; is the client connected (pybullet.connect)?") from None
        finally:
            os.unlink(path)
        self._joint_index: dict[str, int] = {}
        base_name = p.getBodyInfo(self.body_id, physicsClientId=self.client_id)[0].decode()
        self._link_index: dict[str, int] = {base_name: -1}
        for i in range(p.getNumJoints(self.body_id, physicsClientId=self.client_id)):
            info = p.getJointInfo(self.body_id, i, physicsClientId=self.client_id)
            self._joint_index[info[1].decode()] = i
            self._link_index[info[12].decode()] = i

    def joint_index(self, name: str) -> int:
        """pybullet joint index of URDF joint ``name``."""
        try:
            return self._joint_index[name]
        except KeyError:
            raise FlowkitError(f"{self.label}: no URDF joint {name!r}; joints: {list(self._joint_index)}") from None

    def link_index(self, name: str) -> int:
        """pybullet link index of URDF link ``name`` (the base link is -1)."""
        if name not in self._link_index:
            raise FlowkitError(f"{self.label}: no URDF link {name!r}; links: {list(self._link_index)}")
        return self._link_index[name]

    @property
    def link_names(self) -> list[str]:
        """URDF link names (base excluded) in pybullet index order."""
        return list(self._link_index)

    def apply_joint_positions(self, q_by_name: dict[str, float]) -> None:
        """Reset the named joints to the given positions and hold them there with position motors."""
        p = self._p
        idx = [self.joint_index(n) for n in q_by_name]
        vals = [float(v) for v in q_by_name.values()]
        for i, v in zip(idx, vals):
            p.resetJointState(self.body_id, i, v, 0.0, physicsClientId=self.client_id)
        p.setJointMotorControlArray(self.body_id, idx, p.POSITION_CONTROL, targetPositions=vals,
                                    forces=[self.motor_force_n] * len(idx), physicsClientId=self.client_id)

    def read_joint_positions(self) -> dict[str, float]:
        """Current positions of every non-fixed joint, by URDF joint name (from the simulator)."""
        p = self._p
        out = {}
        for n, i in self._joint_index.items():
            if p.getJointInfo(self.body_id, i, physicsClientId=self.client_id)[2] != p.JOINT_FIXED:
                out[n] = p.getJointState(self.body_id, i, physicsClientId=self.client_id)[0]
        return out

    def link_pose_world(self, link: str) -> np.ndarray:
        """(4, 4) T_world_link of URDF link ``link`` (the URDF link frame, not the inertial frame)."""
        p = self._p
        i = self.link_index(link)
        if i == -1:
            pos, quat = p.getBasePositionAndOrientation(self.body_id, physicsClientId=self.client_id)
        else:
            st = p.getLinkState(self.body_id, i, computeForwardKinematics=True, physicsClientId=self.client_id)
            pos, quat = st[4], st[5]
        R = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return make_T(R, np.array(pos))

    def remove(self) -> None:
        """Remove the body from the simulation."""
        self._p.removeBody(self.body_id, physicsClientId=self.client_id)


def load_static_urdf(client_id: int, urdf_text: str, T_world_base: np.ndarray, label: str) -> int:
    """Load a static (fixed-base) URDF, e.g. a torso or a port marker; returns the body id."""
    return PybulletBody(client_id, urdf_text, T_world_base, label=label).body_id


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()
