"""The calibration check of ``--pipeline stereo`` (issue 13 §1): known answers on synthetic rigs, and what a
user sees for rows that do not line up and for swapped eyes."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flowkit.calib.check import check_rectified_pair, relative_pose_errors_deg
from flowkit.cli.progress import stereo_check_table
from flowkit.errors import ConfigError
from flowkit.etl.runner import ExtractOptions, extract
from flowkit.etl.stages.stereo_check import StereoCheckConfig
from flowkit.testing.synthetic import SyntheticStereoSpec, render_frames, write_frame_dir_episode

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
SPEC = SyntheticStereoSpec(width=320, height=240, num_frames=1, fx_px=300.0, disparity_px=20.0, slope_v=0.01)


def _project(P: np.ndarray) -> np.ndarray:
    return P[:, :2] / P[:, 2:] * 300.0 + [160.0, 120.0]


@pytest.mark.parametrize("angle_deg", [0.0, 2.0])
def test_relative_pose_error_known_answer(angle_deg):
    """Points seen by a right eye 5 mm to the right, turned by angle_deg about y: pycolmap recovers the turn."""
    P = np.random.default_rng(0).uniform([-0.03, -0.02, 0.05], [0.03, 0.02, 0.12], (200, 3))
    R = Rotation.from_euler("y", angle_deg, degrees=True).as_matrix()
    rot, tdir, inliers = relative_pose_errors_deg(_project(P), _project(P @ R.T + [-0.005, 0, 0]), K, (320, 240))
    assert rot == pytest.approx(angle_deg, abs=0.01)
    assert tdir < 0.5 and inliers >= 190


def test_pair_check_measures_rows_disparities_and_swapped_eyes():
    (left, right), = render_frames(SPEC)
    good = check_rectified_pair(left, right, K)
    assert good.vertical_residual_px_median < 0.1 and good.negative_disparity_fraction == 0
    assert 17 < good.disparity_px_median < 24 and good.rotation_error_deg < 0.1
    assert good.translation_direction_error_deg < 1.0
    rows_off = check_rectified_pair(left, np.roll(right, 3, axis=0), K, pose=False)
    assert rows_off.vertical_residual_px_median == pytest.approx(3.0, abs=0.1)
    swapped = check_rectified_pair(right, left, K, pose=False)
    assert swapped.negative_disparity_fraction > 0.95
    assert check_rectified_pair(np.full_like(left, 128), np.full_like(right, 128), K) is None  # no texture


def test_config_is_checked():
    with pytest.raises(ConfigError, match="frames_checked"):
        StereoCheckConfig(frames_checked=0)
    with pytest.raises(ConfigError, match="min_valid_fraction"):
        StereoCheckConfig(min_valid_fraction=2.0)


def _episode(root, name, spec, *, roll_right_rows=0, swap=False):
    ep = write_frame_dir_episode(root / name, spec)
    if roll_right_rows:
        for p in sorted((ep / "right").glob("*.png")):
            cv2.imwrite(str(p), np.roll(cv2.imread(str(p)), roll_right_rows, axis=0))
    if swap:
        shutil.move(ep / "left", ep / "tmp")
        shutil.move(ep / "right", ep / "left")
        shutil.move(ep / "tmp", ep / "right")
    return ep


def test_stereo_pipeline_reports_the_check_and_warns_about_rows_and_swapped_eyes(tmp_path):
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=3, fx_px=150.0, disparity_px=12.0, slope_v=0.01)
    _episode(tmp_path / "in", "good", spec)
    _episode(tmp_path / "in", "rows", spec, roll_right_rows=4)
    _episode(tmp_path / "in", "swapped", spec, swap=True)
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", workers=1))
    assert r.ok
    by = {e.episode: e for e in r.episodes}
    meta = {name: {s.stage: s.meta for s in e.stages}["stereo_check"] for name, e in by.items()}
    warnings = {name: " ".join(e.warnings) for name, e in by.items()}

    assert meta["good"]["vertical_residual_px_median"] < 0.2 and meta["good"]["valid_fraction"] > 0.5
    assert abs(meta["good"]["depth_mm_p50"] - 150.0 * 5.0 / 12.0) < 5  # 62.5 mm
    assert meta["good"]["frames_checked"] == 3
    assert "stereo_check" not in warnings["good"]

    assert meta["rows"]["vertical_residual_px_median"] == pytest.approx(4.0, abs=0.2)
    assert "px apart vertically" in warnings["rows"] and "--calibration-scale" in warnings["rows"]

    assert meta["swapped"]["negative_disparity_fraction"] > 0.9
    assert "eyes look swapped" in warnings["swapped"]

    # the CLI's table: one row per episode, the figures above
    table = stereo_check_table(r)
    assert table is not None and table.row_count == 3
    # a cached rerun reports the same figures from the manifests
    again = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", workers=1))
    assert {s.stage: s.status for s in again.episodes[0].stages}["stereo_check"] == "cached"
    assert {e.episode: {s.stage: s.meta for s in e.stages}["stereo_check"] for e in again.episodes} == meta


def test_a_close_range_simulated_rig_gets_a_search_range_that_covers_it(tmp_path):
    """Issue 13 §6: a simulated rig whose tools and needle have disparities beyond 64 px (320x240, 20 mm
    baseline: 52-79 px, median 69) gets a range from its calibration that covers them; the old fixed 64
    saturates and now warns."""
    import json

    from flowkit.etl.cache import load_array
    from flowkit.sim.record import RecordConfig, record

    record(RecordConfig(task="needle_pickup", episodes=1, seed=3, out=tmp_path / "videos", resolution=(320, 240),
                        baseline_m=0.02, max_frames=4))
    ep = tmp_path / "videos" / "needle_pickup_dvrk_00003"
    gt = np.load(ep / "gt" / "masks.npz")
    z_true = gt["depth_left_m"].astype(np.float32)
    scene = (gt["masks_object"] > 0) | (gt["masks_tools"] > 0)
    fx = json.loads((ep / "calibration.json").read_text())["left"]["K"][0][0]
    assert np.median(fx * 0.02 / z_true[scene]) > 64  # the premise: beyond the old default

    def run(name, *overrides):
        r = extract(ExtractOptions(pipeline="stereo", input=ep, out=tmp_path / name, overrides=overrides, workers=1))
        (e,) = r.episodes
        assert e.ok, e.error
        z = np.asarray(load_array(r.cache_dir / "episodes" / e.episode / "depth" / "depth_m"))
        ok = scene & np.isfinite(z)
        return float(np.median(np.abs(z[ok] - z_true[ok]))) * 1000, ok.sum() / scene.sum(), " ".join(e.warnings)

    err_mm, valid, warnings = run("derived")
    err64_mm, _, warnings64 = run("fixed64", "disparity.num_disparities=64")
    assert "nearer than the disparity search" not in warnings
    assert "nearer than the disparity search covers (largest disparity 63 px" in warnings64
    # measured: 2.3 mm median depth error on the object and tools with the derived range, 5.65 mm at 64
    assert err_mm < 3.0 and valid > 0.3, (err_mm, valid)
    assert err64_mm > 1.8 * err_mm, (err64_mm, err_mm)
