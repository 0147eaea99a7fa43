"""Is one episode fit for the dataset? Checked before LeRobot sees it, so one bad episode is reported and
skipped instead of failing the dataset write (or aborting the process in LeRobot's statistics).

:func:`check_episode` is pure (arrays in, a :class:`DatasetLayout` and fps out, :class:`InputError` with the
episode's name and the fix otherwise); :func:`flowkit.dataset.from_cache.write_dataset_from_results` calls
it for every extracted episode and marks a refused one failed.
"""

from __future__ import annotations

import numpy as np

from flowkit.dataset.episode import EpisodeArrays
from flowkit.dataset.features import DatasetLayout
from flowkit.errors import InputError

MIN_FRAMES = 2
"""Fewest frames an episode may have: LeRobot's per-episode statistics of a single frame have other shapes
than every other episode's and fail (ValueError, or SIGABRT in its native code); one frame also has no
motion to learn from."""


def include_actions_for(arrays: EpisodeArrays, setting: bool | None, dataset: DatasetLayout | None) -> bool:
    """Whether ``arrays`` gets ``observation.state``/``action``, given ``DatasetWriterConfig.include_actions``
    (``setting``) and the layout of the dataset it joins (None: a new dataset).

    None follows the data: on when the episode has kinematics (``ee_pose_world``), except that an existing
    dataset keeps its features (one written without them stays without). True requires kinematics; False
    never writes them.
    """
    if setting is None:
        has = arrays.ee_pose_world is not None
        return has if dataset is None else has and dataset.n_arms is not None
    if setting and arrays.ee_pose_world is None:
        raise InputError(
            f"episode {arrays.name!r}: include_actions is set but the recording has no kinematics "
            "(gt/ee_pose_world.npy, gt/jaw_angle_rad.npy); set dataset include_actions to null (on when "
            "present) or false"
        )
    return bool(setting)


def check_episode(
    arrays: EpisodeArrays,
    *,
    image_hw: tuple[int, int],
    include_actions: bool | None,
    dataset: tuple[DatasetLayout, int] | None = None,
) -> tuple[DatasetLayout, int]:
    """Raise :class:`InputError` unless ``arrays`` can be written as one more episode of a dataset.

    ``image_hw``: (height, width) of one rectified eye, pixels. ``dataset``: the (layout, fps) the
    dataset already has (from its ``meta/flowkit/dataset.json`` or from the first episode of this run);
    None for the first episode. ``include_actions``: ``DatasetWriterConfig.include_actions`` (resolved by
    :func:`include_actions_for`). Returns this episode's (layout, integer fps). Checks: at least
    ``MIN_FRAMES`` frames; no contact without a tool (a tool-free recording
    is allowed and has contact 0 everywhere); finite cloud rows within ``count``; finite covered
    queries (finite contact is checked by :class:`EpisodeArrays` itself); the same N, H, tools, image size and fps as the dataset (fewer queries K are padded
    by the writer, more are refused).
    """
    where = f"episode {arrays.name!r}"
    T = arrays.num_frames
    if T < MIN_FRAMES:
        raise InputError(
            f"{where}: has {T} frame(s) but a dataset episode needs at least {MIN_FRAMES} (LeRobot's statistics "
            "and the contact-flow targets need motion); record a longer episode or remove it from the input"
        )
    if arrays.num_tools == 0 and np.any(np.asarray(arrays.contact) > 0):
        t, k = (int(i) for i in np.argwhere(np.asarray(arrays.contact) > 0)[0])
        raise InputError(
            f"{where}: has no tools but contact[{t}, {k}] > 0; a tool-free recording has no contact (contact "
            "comes from a jaw, Eqs. 3-4): the contact stage's cache entry is stale, rerun flowkit extract with "
            "--from contact"
        )
    points = np.asarray(arrays.points_obj_m, dtype=np.float64)
    count = np.asarray(arrays.count)
    real = np.arange(arrays.num_points)[None, :] < count[:, None]
    bad = real & ~np.isfinite(points).all(axis=-1)
    if bad.any():
        t, n = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            f"{where}: object cloud points_obj_m[{t}, {n}] is NaN or inf ({int(bad.sum())} bad point(s) in "
            f"{int(bad.any(axis=1).sum())} frame(s)); the pointclouds stage's cache entry is corrupt: rerun "
            "flowkit extract with --from pointclouds"
        )
    queries = np.asarray(arrays.queries_smooth_m, dtype=np.float64)
    covered = np.asarray(arrays.coverage, dtype=bool)
    bad_q = covered & ~np.isfinite(queries).all(axis=-1)
    if bad_q.any():
        t, k = (int(i) for i in np.argwhere(bad_q)[0])
        raise InputError(
            f"{where}: query {k} is covered at frame {t} but its position queries_smooth_m is NaN or inf; the "
            "splines stage's cache entry is corrupt: rerun flowkit extract with --from splines"
        )
    fps = round(float(arrays.fps))
    with_actions = include_actions_for(arrays, include_actions, None if dataset is None else dataset[0])
    layout = DatasetLayout(K=arrays.num_queries, N=arrays.num_points, H=int(arrays.horizon),
                           n_tools=arrays.num_tools, image_hw=tuple(int(x) for x in image_hw),
                           n_arms=arrays.num_arms if with_actions else None)
    if dataset is None:
        return layout, fps
    want, want_fps = dataset
    for name, mine, theirs in (("cloud points N", layout.N, want.N), ("horizon H", layout.H, want.H),
                               ("tools", layout.n_tools, want.n_tools),
                               ("image size (h, w)", layout.image_hw, tuple(want.image_hw)),
                               ("action arms", layout.n_arms, want.n_arms), ("fps", fps, want_fps)):
        if mine != theirs:
            raise InputError(
                f"{where}: {name} is {mine} but the dataset's other episodes have {theirs}; every episode of "
                "a dataset shares them: extract this one into another --out, or fix its input"
            )
    if layout.K > want.K:
        raise InputError(
            f"{where}: has {layout.K} queries but the dataset has K={want.K}; extract it into another --out"
        )
    return want, want_fps
