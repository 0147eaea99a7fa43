"""Rerun logging of a simulator snapshot (``flowkit.sim.view(..., rerun=True)``)."""

from __future__ import annotations

import numpy as np


def log_sim_snapshot(data, *, prompts: dict | None = None, frame: int = 0) -> None:
    """Log frame ``frame`` of an :class:`flowkit.sim.EpisodeData`: stereo images, the left camera, object
    track points, jaw key points and prompt clicks, under ``world/...``."""
    import rerun as rr

    rig = data.rig
    K = rig.K
    rr.log("world/camera/left", rr.Transform3D(translation=rig.T_world_cam[:3, 3], mat3x3=rig.T_world_cam[:3, :3]),
           static=True)
    rr.log("world/camera/left", rr.Pinhole(image_from_camera=K, resolution=[rig.config.width, rig.config.height]),
           static=True)
    rr.set_time("frame", sequence=frame)
    rr.log("world/camera/left/image", rr.Image(data.rgb_left[frame]))
    rr.log("world/camera/right/image", rr.Image(data.rgb_right[frame]))
    vis = data.track_visible[frame]
    colors = np.where(vis[:, None], [[40, 220, 90]], [[200, 60, 60]]).astype(np.uint8)
    rr.log("world/object/points", rr.Points3D(data.tracks_world_m[frame], colors=colors, radii=0.0006))
    jaw = data.jaw_points_world_m[frame].reshape(-1, 3)
    rr.log("world/tools/jaw_points", rr.Points3D(jaw, radii=0.0008, colors=[[240, 200, 40]]))
    if prompts is not None:
        pts = np.array(prompts["object"]["points"], dtype=np.float32)
        rr.log("world/camera/left/image/prompts", rr.Points2D(pts, radii=3.0, colors=[[255, 255, 255]]))
        u0, v0, u1, v1 = prompts["object"]["box"]
        rr.log("world/camera/left/image/box", rr.Boxes2D(array=[u0, v0, u1, v1], array_format=rr.Box2DFormat.XYXY))


def view_scene(task: str, robot: str = "dvrk", *, seed: int = 0, viewpoint: str = "default",
               resolution: tuple[int, int] = (640, 480), save=None):
    """``flowkit sim view``: render frame 0 of a task scene and show it in rerun.

    With ``save`` (or on a headless machine, where no viewer can be spawned) the recording is written to
    an .rrd file whose path is returned; otherwise a viewer is spawned and None is returned.
    """
    from pathlib import Path

    import rerun as rr

    from flowkit.sim.record import view

    rr.init("flowkit", recording_id=f"sim-{task}-{robot}-{seed}")
    path = None
    if save is None:
        try:
            rr.spawn()
        except Exception:  # no viewer binary / no display
            path = Path(f"flowkit-sim-{task}-{robot}-{seed}.rrd").absolute()
    else:
        path = Path(save)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        rr.save(str(path))
    view(task, robot, seed=seed, resolution=resolution, viewpoint=viewpoint, rerun=True)
    rr.disconnect()
    return path
