"""Rerun view of one episode of a flowkit contact-flow dataset, from the dataset alone.

Entity tree (timeline ``frame``, sequence = frame index within the episode; ``time`` in seconds):

- ``cameras/left/image``, ``cameras/right/image``: the decoded stereo videos;
- ``world/object/pointcloud``: the object cloud (real points only);
- ``world/object/queries``: queries q_t coloured by contact (blue 0 -> red 1), grey when not visible;
- ``world/object/contact_flow``: the valid contact-flow targets as arrows from q_t over h = 1..H,
  coloured by c_{t+h};
- ``world/tools/tool{i}/jaw``: jaw midpoints, green open / red closed;
- ``plots/contact``: every query's contact score over time, one series per query.

Everything is in the canonical object frame, metres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from flowkit.dataset import keys
from flowkit.dataset.meta import read_layout
from flowkit.dataset.reader import episode_arrays, episode_bounds, load_dataset

_GREY = np.array([150, 150, 150], dtype=np.uint8)
_OPEN = np.array([40, 200, 60], dtype=np.uint8)
_CLOSED = np.array([230, 40, 40], dtype=np.uint8)


def contact_colors(contact: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours for contact scores in [0, 1]: blue at 0, red at 1."""
    c = np.clip(np.asarray(contact, dtype=np.float32), 0.0, 1.0)[..., None]
    blue, red = np.array([40, 90, 255], np.float32), np.array([255, 40, 30], np.float32)
    return ((1 - c) * blue + c * red).astype(np.uint8)


def dataset_blueprint(n_tools: int) -> rrb.Blueprint:
    """3D object view on the left; both images and the contact plot on the right."""
    del n_tools  # every tool lives under world/tools; kept for a per-tool layout later
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="object frame"),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="cameras/left", name="left"),
                    rrb.Spatial2DView(origin="cameras/right", name="right"),
                ),
                rrb.TimeSeriesView(origin="plots/contact", name="contact per query"),
                row_shares=[2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_dataset_episode(
    root: str | Path,
    episode_index: int,
    *,
    recording: rr.RecordingStream,
    save_path: str | Path | None = None,
    video_backend: str | None = None,
) -> None:
    """Log episode ``episode_index`` of the dataset at ``root`` to ``recording``.

    With ``save_path`` the recording is written to that ``.rrd`` file (headless); otherwise the caller
    chose the sink (``recording.spawn()``, ``serve_grpc``, ...) before calling.
    """
    root = Path(root)
    layout = read_layout(root)
    blueprint = dataset_blueprint(layout.n_tools)
    if save_path is not None:
        Path(save_path).parent.mkdir(parents=True, exist_ok=True)
        recording.save(str(save_path), default_blueprint=blueprint)
    else:
        recording.send_blueprint(blueprint)

    dataset = load_dataset(root, video_backend=video_backend)
    start, stop = episode_bounds(dataset, episode_index)
    cols = [
        keys.POINTCLOUD,
        keys.POINTCLOUD_COUNT,
        keys.QUERIES,
        keys.QUERY_VISIBILITY,
        keys.CONTACT,
        keys.CONTACT_FLOW,
        keys.CONTACT_FLOW_VALID,
        "timestamp",
    ]
    for tool in range(layout.n_tools):
        cols += [keys.jaw_midpoint(tool), keys.jaw_closed(tool), keys.jaw_valid(tool)]
    arr = episode_arrays(dataset, episode_index, cols)
    T = stop - start

    recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    recording.log(
        "plots/contact",
        rr.SeriesLines(names=[f"q{k}" for k in range(layout.K)], colors=_series_colors(layout.K)),
        static=True,
    )
    recording.send_columns(
        "plots/contact",
        indexes=[rr.TimeColumn("frame", sequence=np.arange(T))],
        columns=rr.Scalars.columns(scalars=arr[keys.CONTACT].reshape(-1)).partition([layout.K] * T),
    )

    for t in range(T):
        recording.set_time("frame", sequence=t)
        recording.set_time("time", duration=float(np.asarray(arr["timestamp"][t]).reshape(-1)[0]))
        item = dataset[start + t]
        for side, key in (("left", keys.IMAGE_LEFT), ("right", keys.IMAGE_RIGHT)):
            img = (item[key].clamp(0, 1) * 255).round().to(dtype=_uint8()).permute(1, 2, 0).numpy()
            recording.log(f"cameras/{side}/image", rr.Image(img))

        count = int(np.asarray(arr[keys.POINTCLOUD_COUNT][t]).reshape(-1)[0])
        recording.log(
            "world/object/pointcloud",
            rr.Points3D(arr[keys.POINTCLOUD][t][:count], radii=0.0005, colors=[200, 200, 200]),
        )
        queries, vis, contact = (
            arr[keys.QUERIES][t],
            arr[keys.QUERY_VISIBILITY][t] > 0.5,
            arr[keys.CONTACT][t],
        )
        colors = np.where(vis[:, None], contact_colors(contact), _GREY)
        recording.log(
            "world/object/queries",
            rr.Points3D(queries, colors=colors, radii=0.001, labels=[f"q{k}" for k in range(layout.K)]),
        )

        flow, valid = arr[keys.CONTACT_FLOW][t], arr[keys.CONTACT_FLOW_VALID][t] > 0.5  # (K,H,4), (K,H)
        k_idx, _ = np.nonzero(valid)
        recording.log(
            "world/object/contact_flow",
            rr.Arrows3D(
                origins=queries[k_idx],
                vectors=flow[valid][:, :3],
                colors=contact_colors(flow[valid][:, 3]),
                radii=0.0002,
            ),
        )
        for tool in range(layout.n_tools):
            entity = f"world/tools/tool{tool}/jaw"
            if arr[keys.jaw_valid(tool)][t].reshape(-1)[0] < 0.5:
                recording.log(entity, rr.Clear(recursive=False))
                continue
            closed = arr[keys.jaw_closed(tool)][t].reshape(-1)[0] > 0.5
            recording.log(
                entity,
                rr.Points3D(
                    arr[keys.jaw_midpoint(tool)][t][None],
                    radii=0.002,
                    colors=_CLOSED if closed else _OPEN,
                    labels=[f"tool{tool} {'closed' if closed else 'open'}"],
                ),
            )
    recording.flush()


def _series_colors(K: int) -> np.ndarray:
    hues = np.linspace(0.0, 1.0, K, endpoint=False)
    rgb = np.stack([np.abs(hues * 6 - 3) - 1, 2 - np.abs(hues * 6 - 2), 2 - np.abs(hues * 6 - 4)], axis=-1)
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def _uint8():
    import torch

    return torch.uint8
