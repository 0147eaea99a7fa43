"""Small synthetic contact-flow episodes for the dataset tests (also used by the kill-test child)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from flowkit.dataset.episode import EpisodeArrays

IMAGE_HW = (48, 64)
FPS = 10


def stereo_frames(
    T: int, seed: int, hw: tuple[int, int] = IMAGE_HW
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """T smooth stereo pairs: a colour gradient with a bright square moving right (left/right offset)."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    for t in range(T):
        base = np.stack(
            [(xx * 255 // w), (yy * 255 // h), np.full_like(xx, (40 * seed + 20 * t) % 256)], axis=-1
        ).astype(np.uint8)
        left, right = base.copy(), base.copy()
        x0 = 4 + 3 * t
        left[10:22, x0 : x0 + 12] = 250
        right[10:22, max(x0 - 4, 0) : x0 + 8] = 250
        yield left, right


def make_episode(
    name: str,
    *,
    T: int = 8,
    K: int = 8,
    N: int = 32,
    H: int = 4,
    n_tools: int = 2,
    seed: int = 0,
    task: str = "grasp and lift the tissue",
    with_actions: bool = False,
    fps: float = FPS,
    robot_type: str | None = None,
) -> EpisodeArrays:
    """A deterministic episode: queries drift along +x, query 0 uncovered at the end, one tool closes."""
    rng = np.random.default_rng(seed)
    points = rng.normal(scale=0.01, size=(T, N, 3)).astype(np.float32)
    count = np.full(T, N - 2, dtype=np.int64)
    base = rng.normal(scale=0.01, size=(K, 3))
    queries = (base[None] + np.arange(T)[:, None, None] * np.array([0.001, 0.0, 0.0])).astype(np.float32)
    coverage = np.ones((T, K), dtype=bool)
    coverage[T - 2 :, 0] = False
    queries[~coverage] = np.nan
    visibility = coverage.copy()
    visibility[1, 1] = False
    contact = np.zeros((T, K), dtype=np.float32)
    contact[2:5, 2] = [0.3, 0.8, 0.9]  # one rising edge over 0.5 at t=3
    contact[6:, 3] = 0.7  # second rising edge at t=6
    if not n_tools:
        contact[:] = 0.0  # no tool, no contact
    jaw = rng.normal(scale=0.01, size=(T, n_tools, 3)).astype(np.float32)
    closed = np.zeros((T, n_tools), dtype=bool)
    if n_tools:  # a tool-free recording (tissue motion only) has no jaw at all
        jaw[0, n_tools - 1] = np.nan  # last tool not located at frame 0
        closed[3:, 0] = True
    pose = None
    jaw_angle = None
    if with_actions:
        pose = np.tile(np.eye(4), (T, 2, 1, 1))
        pose[:, :, 0, 3] = np.arange(T)[:, None] * 0.01
        jaw_angle = np.linspace(0.5, 0.0, T)[:, None].repeat(2, axis=1)
    return EpisodeArrays(
        name=name,
        task=task,
        fps=fps,
        horizon=H,
        frames=stereo_frames(T, seed),
        points_obj_m=points,
        count=count,
        queries_smooth_m=queries,
        coverage=coverage,
        visibility=visibility,
        contact=contact,
        jaw_midpoint_obj_m=jaw,
        jaw_closed=closed,
        origin_world_m=np.array([0.1, -0.2, 0.3]),
        calibration={"baseline_m": 0.005, "K_left": np.eye(3)},
        config={"tracker": "lk", "H": H},
        quality={"tracker_lost": 0},
        ee_pose_world=pose,
        jaw_angle_rad=jaw_angle,
        robot_type=robot_type,
    )
