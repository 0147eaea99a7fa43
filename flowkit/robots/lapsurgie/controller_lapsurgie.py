"""LapSurgie's imprecise Cartesian controller, in pure numpy: first-order lag, static bias, Gaussian noise.

Per servo step of ``dt_s`` the filtered pose moves a fraction ``alpha = 1 - exp(-dt / tau)`` of the way
to the command (positions linearly, orientations along the geodesic); the executed pose is the filtered
one plus ``bias_m`` plus ``N(0, noise_std_m^2)`` per axis. ``tau = 0`` disables the lag.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


class ImpreciseTracker:
    """Stateful filter of commanded T_world_tip poses; seeded, so runs are reproducible."""

    def __init__(self, *, dt_s: float, lag_time_constant_s: float, bias_m: np.ndarray, noise_std_m: float,
                 seed: int):
        self.alpha = 1.0 if lag_time_constant_s <= 0 else 1.0 - math.exp(-dt_s / lag_time_constant_s)
        self.bias_m = np.asarray(bias_m, float)
        self.noise_std_m = float(noise_std_m)
        self.rng = np.random.default_rng(seed)
        self._T_filtered: np.ndarray | None = None

    def reset(self, T_world_tip: np.ndarray) -> None:
        """Set the filter state to ``T_world_tip`` (no lag transient afterwards)."""
        self._T_filtered = np.array(T_world_tip, float)

    @property
    def filtered_pose(self) -> np.ndarray | None:
        """(4, 4) current filtered pose (before bias and noise), or None before the first reset."""
        return None if self._T_filtered is None else self._T_filtered.copy()

    def get_state(self) -> tuple:
        """Opaque state (filter pose and generator state) for :meth:`set_state` (used to roll back)."""
        return (None if self._T_filtered is None else self._T_filtered.copy(), self.rng.bit_generator.state)

    def set_state(self, state: tuple) -> None:
        """Restore a state from :meth:`get_state`."""
        self._T_filtered, self.rng.bit_generator.state = state[0], state[1]

    def step(self, T_cmd: np.ndarray) -> np.ndarray:
        """Advance one step toward ``T_cmd`` (4, 4); return the executed pose (4, 4)."""
        if self._T_filtered is None:
            self.reset(T_cmd)
        Tf = self._T_filtered
        a = self.alpha
        Tn = np.eye(4)
        Tn[:3, 3] = Tf[:3, 3] + a * (T_cmd[:3, 3] - Tf[:3, 3])
        d = Rotation.from_matrix(Tf[:3, :3].T @ T_cmd[:3, :3]).as_rotvec()
        Tn[:3, :3] = Tf[:3, :3] @ Rotation.from_rotvec(a * d).as_matrix()
        self._T_filtered = Tn
        T_exec = Tn.copy()
        T_exec[:3, 3] += self.bias_m
        if self.noise_std_m > 0:
            T_exec[:3, 3] += self.rng.normal(0.0, self.noise_std_m, 3)
        return T_exec
