"""End to end on the simulator: two short needle_pickup recordings at 320x240 -> ``flowkit extract`` with
the default pipeline -> the stage cache checked against the recordings' gt/, and the LeRobot dataset
checked through ``LeRobotDataset`` itself; the dataset written beside the extraction (overlapped) equals the
one written after it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial import cKDTree

from flowkit.dataset import keys
from flowkit.dataset.reader import load_dataset
from flowkit.etl.cache import load_array
from flowkit.etl.pipeline import load_pipeline
from flowkit.etl.runner import ExtractOptions, extract

EPISODES = ("needle_pickup_dvrk_00000", "needle_pickup_dvrk_00001")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from flowkit.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("e2e")
    videos = root / "videos"
    record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=2, out=videos, seed=0, resolution=(320, 240)))
    report = extract(ExtractOptions(input=videos, out=root / "ds", threads=1))
    return root, videos, report


#: test_contact_grades_on_the_short_recordings: bounds around the measured values (see its docstring).
MAX_PERCEPTION_ERR, MIN_PERCEPTION_F1, MAX_GRASP_ERR_M = 0.2, 0.2, 0.008  # measured 0.160, 0.31; 4.2 mm and a miss


def _stage(report, episode: str, stage: str, name: str) -> np.ndarray:
    return np.asarray(load_array(Path(report.cache_dir) / "episodes" / episode / stage / name))


def test_every_episode_extracts_and_the_dataset_is_written_beside_it(run):
    _, _, report = run
    assert [e.episode for e in report.episodes] == list(EPISODES)
    assert report.ok, [e.error for e in report.episodes]
    ds = report.dataset
    assert ds is not None and ds.written == EPISODES
    assert ds.frames_written == sum(e.num_frames for e in report.episodes)
    # overlapped: the writer ran while the second episode extracted, so only part of it is left at the end
    assert 0.0 <= report.dataset_tail_s <= ds.seconds


def test_pixel_lengths_follow_the_episode_width(run):
    # The default pipeline's pixel lengths are for 640-px-wide images; these recordings are 320 wide, so
    # the runner ran tracks2d and tools with half of them, and their cache keys say so.
    _, _, report = run

    def manifest(stage: str) -> dict:
        return json.loads((Path(report.cache_dir) / "episodes" / EPISODES[0] / stage / "manifest.json").read_text())

    assert manifest("tracks2d")["config"]["win_size_px"] == 7 and manifest("tracks2d")["config"]["jaw_win_size_px"] == 17
    assert manifest("tools")["config"]["mask_radius_px"] == 3
    assert manifest("masks")["config"] == load_pipeline("default").stages[1].config.to_dict()  # none of its fields scaled


def test_tracks_and_contact_against_ground_truth(run):
    """Bounds for 320x240 (benchmarks/bench_extraction.py measures 640x480 over 20 episodes per task)."""
    _, videos, report = run
    grasped = 0
    for ep in EPISODES:
        gt = videos / ep / "gt"
        gt_tracks = np.load(gt / "tracks_world_m.npy")  # (T, M, 3) true object surface points
        q = _stage(report, ep, "splines", "queries_smooth_m") + _stage(report, ep, "lift3d", "origin_world_m")
        cov = _stage(report, ep, "splines", "coverage")
        contact = _stage(report, ep, "contact", "contact")
        T, K = cov.shape
        assert q.shape == (T, K, 3) and gt_tracks.shape[0] == T
        # frame-0 queries lie on the needle: within 5 mm of a true surface point (stereo at 320x240: the
        # needle is 1-3 px wide and one pixel of disparity is ~4 mm of depth here)
        ok0 = cov[0]
        assert ok0.sum() >= 10 and ok0.mean() > 0.8
        d0, idx = cKDTree(gt_tracks[0]).query(q[0, ok0])
        assert np.median(d0) < 0.005, f"{ep}: frame-0 offset median {np.median(d0) * 1000:.2f} mm"
        # flow: each query's displacement since frame 0 follows its nearest true point's
        err = []
        for j, k in enumerate(np.flatnonzero(ok0)):
            m = cov[:, k]
            err.extend(np.linalg.norm((q[m, k] - q[0, k]) - (gt_tracks[m, idx[j]] - gt_tracks[0, idx[j]]), axis=-1))
        assert np.median(err) < 0.001, f"{ep}: flow error median {np.median(err) * 1000:.2f} mm"
        # contact: in [0, 1], zero before the jaw first closes on the needle in gt, and it lights up after
        assert np.all((contact >= 0) & (contact <= 1))
        gt_contact = np.load(gt / "contact.npy").any(axis=(1, 2))  # (T,) any true contact
        onset = int(np.flatnonzero(gt_contact)[0])
        outcome = json.loads((gt / "outcome.json").read_text())
        grasp = np.asarray(next(iter(outcome["grasp_point_world_m"].values())))
        assert contact[: max(onset - 10, 1)].max() < 0.5, f"{ep}: contact before the jaw reached the needle"
        if contact[onset:].max() > 0.5:
            grasped += 1
            # the grasped query (highest contact after the onset, among those seen then) is near the true grasp point
            peak = np.where(cov[onset], contact[onset:].max(axis=0), -1.0)
            k = int(np.argmax(peak))
            off = np.linalg.norm(q[onset, k] - grasp)
            assert off < 0.015, f"{ep}: grasped query {off * 1000:.1f} mm from the true grasp point"
    assert grasped >= 1, "no episode's contact rose above 0.5 after the true grasp"


def test_contact_grades_on_the_short_recordings(run):
    """Both yardsticks of flowkit.sim.grading on the two 320x240 needle_pickup episodes (issue 14): the
    extracted contact against Eqs. 3-4 on the true inputs (perception grade), and the grasp point along the
    needle's arc. Bounds from the measured values (printed on failure) with a margin."""
    from flowkit.sim.grading import attach_queries, grade_contact, grasp_point_errors_m, true_input_contact
    from flowkit.sim.truth_dataset import recording_tool_arms

    _, videos, report = run
    grades, grasp = [], []
    for ep in EPISODES:
        gt = videos / ep / "gt"
        q = _stage(report, ep, "splines", "queries_smooth_m") + _stage(report, ep, "lift3d", "origin_world_m")
        cov = _stage(report, ep, "splines", "coverage")
        contact = _stage(report, ep, "contact", "contact")
        tracks = np.load(gt / "tracks_world_m.npy")
        tq = attach_queries(q, cov, tracks, np.load(gt / "track_visible.npy"))
        tools = recording_tool_arms(videos / ep)
        jaw = np.load(gt / "jaw_points_world_m.npy")
        c_true = true_input_contact(tq, jaw[:, tools], np.load(gt / "jaw_closed.npy")[:, tools])
        grades.append(grade_contact(contact, c_true, cov))
        points = json.loads((gt / "outcome.json").read_text())["grasp_point_world_m"]
        grasp += grasp_point_errors_m(q, cov, contact, np.load(gt / "contact.npy"), points, tracks, arc=True)
    g = grades[0] + grades[1]
    msg = f"perception grade: mean abs err {g.mean_abs_error:.3f}, F1 {g.f1:.2f}; grasp err {np.round(grasp, 4)} m"
    assert g.samples > 100 and g.mean_abs_error < MAX_PERCEPTION_ERR, msg
    assert g.f1 > MIN_PERCEPTION_F1, msg
    assert min(grasp) < MAX_GRASP_ERR_M, msg  # at least one episode's grasp point found along the arc


def test_dataset_loads_with_lerobot_and_gives_back_the_cache(run):
    root, _, report = run
    ds = load_dataset(root / "ds", video_backend="pyav")
    assert ds.num_episodes == 2 and ds.num_frames == sum(e.num_frames for e in report.episodes)
    first = report.episodes[0]
    contact = _stage(report, first.episode, "contact", "contact")
    k = contact.shape[1]
    item = ds[5]
    np.testing.assert_allclose(item[keys.CONTACT].numpy()[:k], contact[5], atol=1e-6)
    assert tuple(item[keys.IMAGE_LEFT].shape) == (3, 240, 320)


def test_overlapped_writing_gives_the_same_dataset(run):
    root, videos, report = run
    serial = extract(ExtractOptions(input=videos, out=root / "ds_serial", cache=report.cache_dir, threads=1,
                                    overlap_write=False))
    assert serial.ok and serial.dataset.written == EPISODES
    assert serial.dataset_tail_s == pytest.approx(serial.dataset.seconds, abs=0.5)
    a = sorted((root / "ds" / "data").rglob("*.parquet"))
    b = sorted((root / "ds_serial" / "data").rglob("*.parquet"))
    assert [p.relative_to(root / "ds") for p in a] == [p.relative_to(root / "ds_serial") for p in b]
    for pa, pb in zip(a, b):
        ta, tb = pq.read_table(pa), pq.read_table(pb)
        assert ta.equals(tb), f"{pa.name} differs between overlapped and serial writing"
