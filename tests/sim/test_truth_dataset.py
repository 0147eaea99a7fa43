"""True-label datasets from simulator ground truth (``flowkit sim dataset``)."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.dataset import keys
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.errors import InputError
from flowkit.sim.truth_dataset import (
    TruthDatasetConfig,
    jaw_midpoint_world,
    truth_episode_arrays,
    write_truth_dataset,
)

FRAMES = 12
CFG = TruthDatasetConfig(num_queries=8, num_points=64, horizon=4, writer=DatasetWriterConfig(parallel_encoding=False))


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """One short needle_pickup recording at 64x48 (the object is a few pixels: a sparse cloud)."""
    from flowkit.sim.record import RecordConfig, record

    out = tmp_path_factory.mktemp("sim") / "videos"
    record(RecordConfig(task="needle_pickup", episodes=1, out=out, resolution=(64, 48), max_frames=FRAMES))
    return out


@pytest.fixture(scope="module")
def truth_ds(recordings, tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "ds-true"
    write_truth_dataset(recordings, root, CFG)
    return root


def test_jaw_midpoint_follows_the_tools_stage_rule():
    pts = np.array([[[0.0, 0.0, 0.0], [0.002, 0.0, 0.0], [0.001, 0.0, 0.01]]])  # tip a, tip b, pivot
    np.testing.assert_allclose(jaw_midpoint_world(pts, "tips"), [[0.001, 0.0, 0.0]])
    np.testing.assert_allclose(jaw_midpoint_world(pts, "grasp_center"), [[0.001, 0.0, 0.005]])


def test_arrays_follow_the_gt_tracks_and_the_contact_stage(recordings):
    from flowkit.etl.stages.contact import ContactFiltered, ContactFilteredConfig

    folder = next(p for p in recordings.iterdir() if p.is_dir())
    a = truth_episode_arrays(folder, CFG)
    tracks = np.load(folder / "gt" / "tracks_world_m.npy").astype(np.float64)
    vis = np.load(folder / "gt" / "track_visible.npy")
    assert a.name == folder.name and a.num_frames == FRAMES and a.num_queries == 8
    np.testing.assert_allclose(a.origin_world_m, tracks[0, vis[0]].mean(0))
    # every query is a gt point followed through the tracks: rigid, so pairwise distances never change
    q = np.asarray(a.queries_smooth_m, dtype=np.float64)
    d = np.linalg.norm(q[:, :, None] - q[:, None], axis=-1)
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-5)
    assert np.asarray(a.coverage).all() and np.asarray(a.visibility)[0].all()
    # the cloud holds the visible gt points of each frame
    assert (np.asarray(a.count) == np.minimum(vis.sum(1), CFG.num_points)).all()
    # the same Eqs. (3)-(4) as the extraction's contact stage, given the same inputs
    stage = ContactFiltered(ContactFilteredConfig())
    out, _ = stage.process(
        type("Ctx", (), {"episode": a.name})(),
        {"lift3d": {"visibility": a.visibility, "queries_obj_m": a.queries_smooth_m},
         "splines": {"queries_smooth_m": a.queries_smooth_m, "coverage": a.coverage},
         "tools": {"jaw_midpoint_obj_m": a.jaw_midpoint_obj_m, "jaw_closed": a.jaw_closed}},
    )
    np.testing.assert_allclose(a.contact, out["contact"], atol=1e-6)


def test_true_label_dataset_validates_and_loads_through_lerobot(truth_ds):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from flowkit.dataset.backend import probe_video_backend
    from flowkit.dataset.validate import validate
    from flowkit.train.data import load_frame_table

    report = validate(truth_ds)
    assert report.ok, report.render()
    ds = LeRobotDataset("flowkit/ds-true", root=truth_ds, video_backend=probe_video_backend())
    assert ds.num_episodes == 1 and len(ds) == FRAMES
    item = ds[3]
    assert item[keys.QUERIES].shape == (8, 3) and item[keys.CONTACT_FLOW].shape == (8, 4, 4)
    table = load_frame_table(truth_ds)
    # true positions are known at every frame: every displacement target inside the episode is valid
    assert table.known.all()
    np.testing.assert_array_equal(table.valid[: FRAMES - 4].min(), 1.0)
    np.testing.assert_array_equal(table.valid, table.contact_valid)


def test_cli_writes_the_dataset_and_resumes(recordings, tmp_path):
    from typer.testing import CliRunner

    from flowkit.cli.main import app

    out = tmp_path / "ds-true"
    args = ["sim", "dataset", str(recordings), "--out", str(out), "--num-queries", "8", "--num-points", "64",
            "--horizon", "4"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "1 episode(s) written" in res.output
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0 and "0 episode(s) written, 1 already there" in res.output, res.output


def test_a_folder_without_recordings_names_the_fix(tmp_path):
    with pytest.raises(InputError, match="flowkit sim record"):
        write_truth_dataset(tmp_path, tmp_path / "out", CFG)
