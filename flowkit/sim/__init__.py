"""flowkit.sim: the pybullet simulator of SurgFlow's tasks (headless, TinyRenderer).

>>> from flowkit.sim import RecordConfig, record
>>> results = record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=2, out="videos"))

Modules: ``camera`` (stereo endoscope, K-exact rendering, viewpoints), ``assets`` (procedural textures and
meshes), ``world`` (pybullet client, soft sheets, stability), ``grasp`` (constraint grasping), ``tasks``
(registered tasks and scripted experts), ``episode`` (one episode in memory), ``record`` (episode folders
on disk). See docs/sim.md.
"""

from flowkit.sim.camera import (
    VIEWPOINTS,
    Lighting,
    StereoCameraConfig,
    StereoRig,
    render_depth_m,
    viewpoint_pose,
)
from flowkit.sim.episode import EpisodeConfig, EpisodeData, run_episode
from flowkit.sim.grasp import GraspConfig, Grasper
from flowkit.sim.record import EpisodeResult, RecordConfig, annotate_prompts, record, view, write_episode
from flowkit.sim.tasks import available_tasks, get_task, register_task
from flowkit.sim.world import PhysicsConfig, SimulationUnstableError, SimWorld

__all__ = [
    "VIEWPOINTS", "EpisodeConfig", "EpisodeData", "EpisodeResult", "GraspConfig", "Grasper", "Lighting",
    "PhysicsConfig", "RecordConfig", "SimWorld", "SimulationUnstableError", "StereoCameraConfig", "StereoRig",
    "annotate_prompts", "available_tasks", "get_task", "record", "register_task", "render_depth_m", "run_episode",
    "view", "viewpoint_pose", "write_episode",
]
