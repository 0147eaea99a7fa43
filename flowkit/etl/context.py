"""What a stage may know about the episode it runs on, besides its input arrays."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowkit.calib.rectify import Rectification
from flowkit.calib.stereo import StereoCalibration


@dataclass
class EpisodeContext:
    """Per-episode facts the runner hands to every stage.

    Attributes:
        episode: episode id (folder or file stem of the recording).
        num_frames: T, the number of stereo frames.
        fps: frames per second of the recording.
        image_size: (width, height) of one eye, pixels (raw and rectified images share it).
        calibration: the stereo calibration of the raw cameras.
        rect: the rectification; ``rect.K_rect`` and ``rect.baseline_m`` define the rectified left camera
            frame in which disparity and depth live, ``rect.T_world_rect`` maps it to the world frame.
        prompts: the frame-0 annotator prompts (:class:`flowkit.etl.prompts.Prompts`) or None when the
            recording has none; only stages that list ``"prompts"`` among their inputs may read it.
        meta: recording metadata (task string, robot name, ...) from ``meta.json`` when present.
        recording_dir: the folder of the recording (its own folder, or the folder holding its file), where
            side files such as ``camera_poses.csv`` are found; None when the caller does not know it.
    """

    episode: str
    num_frames: int
    fps: float
    image_size: tuple[int, int]
    calibration: StereoCalibration
    rect: Rectification
    prompts: Any = None
    meta: dict[str, Any] = field(default_factory=dict)
    recording_dir: Path | None = None
