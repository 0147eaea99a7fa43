"""Errors a user can act on.

Every error raised for bad input names the file, the field and the fix, e.g.
``CalibrationError: right image is 640x480 but calibration says 1280x1024 (calib.yaml: image_size)``.
The CLI prints these without a traceback and exits non-zero.
"""

from __future__ import annotations


class FlowkitError(Exception):
    """Base class of every error flowkit raises for bad input or bad configuration."""


class InputError(FlowkitError):
    """An input recording (video, frames, MCAP, prompts) is missing, unreadable or inconsistent."""


class CalibrationError(FlowkitError):
    """A calibration file is missing, malformed or physically implausible."""


class ConfigError(FlowkitError):
    """A pipeline or stage configuration value is invalid."""


class UnreachableTargetError(FlowkitError):
    """An inverse-kinematics target cannot be reached within the joint limits (or the port constraint)."""


class StageError(FlowkitError):
    """A stage failed on an episode; carries the episode and stage name."""

    def __init__(self, message: str, *, episode: str | None = None, stage: str | None = None):
        self.episode = episode
        self.stage = stage
        prefix = ""
        if episode is not None:
            prefix += f"[episode {episode}]"
        if stage is not None:
            prefix += f"[stage {stage}]"
        super().__init__(f"{prefix} {message}" if prefix else message)


class PluginUnavailableError(FlowkitError):
    """An optional plugin (SAM2, FoundationStereo, CoTracker, ...) was requested but cannot be loaded."""


class LockError(FlowkitError):
    """Another flowkit process holds the lock on this output."""


class CacheError(FlowkitError):
    """A stage-cache file that cannot be read (not a flowkit file, truncated)."""
