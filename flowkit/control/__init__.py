"""Contact flow to robot action (paper Sec. III-D, Eqs. 10-11): gating, the weighted rigid fit, the controller.

- :mod:`flowkit.control.config`: :class:`ControllerConfig`.
- :mod:`flowkit.control.fit`: Eq. (10) solved with Eq. (11) weights, with explicit degenerate fallbacks.
- :mod:`flowkit.control.gating`: contact onset, fixed-radius clusters, cluster-to-arm assignment, q^max.
- :mod:`flowkit.control.orientation`: grasp orientation from the object cloud (tissue normal, needle tangent).
- :mod:`flowkit.control.controller`: :class:`ContactFlowController` with ``reset()`` and ``step()``.

Pure numpy/scipy: no simulator, robot, torch or rerun imports.
"""

from flowkit.control.config import ControllerConfig
from flowkit.control.controller import (
    ArmDecision,
    ArmObservation,
    ContactFlowController,
    ContactFlowPrediction,
    ControlChunk,
    Waypoint,
)
from flowkit.control.fit import RigidDelta, contact_weights, weighted_rigid_fit

__all__ = [
    "ArmDecision",
    "ArmObservation",
    "ContactFlowController",
    "ContactFlowPrediction",
    "ControlChunk",
    "ControllerConfig",
    "RigidDelta",
    "Waypoint",
    "contact_weights",
    "weighted_rigid_fit",
]
