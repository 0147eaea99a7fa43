"""Registered simulator tasks (importing this package registers them)."""

from flowkit.sim.tasks import bimanual_reveal, needle_handover, needle_pickup, single_reveal  # noqa: F401
from flowkit.sim.tasks.base import (
    EXPERT_MODES,
    EpisodeContext,
    Outcome,
    Segment,
    Task,
    TaskScene,
    available_tasks,
    get_task,
    register_task,
)

__all__ = [
    "EXPERT_MODES", "EpisodeContext", "Outcome", "Segment", "Task", "TaskScene", "available_tasks", "get_task",
    "register_task",
]
