"""The stage runner: caching, invalidation, resume after SIGKILL, corruption, locking, failures."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flowkit.errors import ConfigError, InputError, LockError
from flowkit.etl.cache import RunLock, load_array
from flowkit.etl.runner import ExtractOptions, default_cache_dir, extract
from flowkit.testing.synthetic import SyntheticStereoSpec, disparity_field, write_frame_dir_episode

from .conftest import SMALL, tree_bytes


def _statuses(report, episode):
    e = next(x for x in report.episodes if x.episode == episode)
    return {s.stage: s.status for s in e.stages}


def test_second_run_is_fully_cached(episodes, tmp_path):
    opts = ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds")
    r1 = extract(opts)
    assert r1.ok, [e.error for e in r1.episodes]
    assert _statuses(r1, "ep_a") == {"rectify": "computed", "disparity": "computed", "depth": "computed",
                                     "stereo_check": "computed"}
    before = tree_bytes(opts.cache_dir)
    r2 = extract(opts)
    assert _statuses(r2, "ep_a") == {"rectify": "cached", "disparity": "cached", "depth": "cached",
                                     "stereo_check": "cached"}
    assert tree_bytes(opts.cache_dir) == before
    assert opts.cache_dir == default_cache_dir(tmp_path / "ds")
    assert not (tmp_path / "ds").exists() or not any((tmp_path / "ds").rglob("*.npy"))


def test_config_change_recomputes_that_stage_and_later_only(episodes, tmp_path):
    opts = ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds")
    extract(opts)
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", overrides=("disparity.block_size=7",)))
    assert _statuses(r, "ep_a") == {"rectify": "cached", "disparity": "computed", "depth": "computed",
                                    "stereo_check": "computed"}
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds",
                               overrides=("disparity.block_size=7", "depth.max_depth_m=1.5")))
    assert _statuses(r, "ep_a") == {"rectify": "cached", "disparity": "cached", "depth": "computed",
                                    "stereo_check": "computed"}


def test_until_and_from(episodes, tmp_path):
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", until="disparity"))
    assert _statuses(r, "ep_a") == {"rectify": "computed", "disparity": "computed"}
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", from_stage="disparity"))
    assert _statuses(r, "ep_a") == {"rectify": "cached", "disparity": "computed", "depth": "computed",
                                    "stereo_check": "computed"}
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", force=True))
    assert set(_statuses(r, "ep_a").values()) == {"computed"}
    with pytest.raises(ConfigError, match="not in pipeline"):
        extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", until="nonsense"))


def test_disparity_and_depth_known_answer(tmp_path):
    write_frame_dir_episode(tmp_path / "in" / "ep", SMALL)
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds"))
    assert r.ok
    d = np.asarray(load_array(r.cache_dir / "episodes/ep/disparity/disparity_px"))
    z = np.asarray(load_array(r.cache_dir / "episodes/ep/depth/depth_m"))
    gt = disparity_field(SMALL)
    err = np.abs(d[0] - gt)
    # The search range comes from the calibration (fx 110 px, B 5 mm) over 30-200 mm: disparities 1..32, so
    # SGBM cannot match the leftmost min + num = 33 columns; the rest must be dense.
    meta = json.loads((r.cache_dir / "episodes/ep/disparity/manifest.json").read_text())["meta"]
    assert (meta["min_disparity_px"], meta["num_disparities"]) == (1, 32)
    assert np.isfinite(d[0][:, 40:]).mean() > 0.8
    assert not np.isfinite(d[0][:, :32]).any()
    assert np.nanmedian(err) < 0.3
    zgt = SMALL.fx_px * SMALL.baseline_m / gt
    assert np.nanmedian(np.abs(z[0] - zgt) / zgt) < 0.03
    assert d.dtype == np.float32 and d.shape == (SMALL.num_frames, SMALL.height, SMALL.width)


def test_corrupt_entry_is_recomputed_with_a_warning(episodes, tmp_path):
    opts = ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds")
    extract(opts)
    clean = tree_bytes(opts.cache_dir)
    f = opts.cache_dir / "episodes/ep_a/disparity/disparity_px.fkz"  # compressed chunks
    data = bytearray(f.read_bytes())
    data[-5] ^= 0xFF
    f.write_bytes(bytes(data))
    r = extract(opts)
    e = next(x for x in r.episodes if x.episode == "ep_a")
    assert any("corrupt" in w for w in e.warnings)
    assert _statuses(r, "ep_a")["disparity"] == "computed"
    assert tree_bytes(opts.cache_dir) == clean
    # A truncated file and a missing manifest are detected too.
    f.write_bytes(f.read_bytes()[:100])
    (opts.cache_dir / "episodes/ep_b/depth/manifest.json").unlink()
    r = extract(opts)
    warnings = [w for e in r.episodes for w in e.warnings]
    assert any("truncated" in w for w in warnings) and any("no manifest" in w for w in warnings)
    assert tree_bytes(opts.cache_dir) == clean


def test_second_run_while_one_holds_the_lock_refuses(episodes, tmp_path):
    opts = ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds")
    with RunLock(opts.cache_dir / ".lock", "test"):
        with pytest.raises(LockError, match="in use by another flowkit process"):
            extract(opts)


def test_a_failing_episode_does_not_stop_the_others(episodes, tmp_path):
    (episodes / "ep_b" / "calibration.json").unlink()
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds"))
    assert not r.ok
    bad = next(x for x in r.episodes if x.episode == "ep_b")
    assert "no calibration found" in bad.error and "--calibration" in bad.error
    good = next(x for x in r.episodes if x.episode == "ep_a")
    assert good.ok
    assert not (r.cache_dir / "episodes/ep_b/disparity").exists()


def test_calibration_size_mismatch_is_reported(episodes, tmp_path):
    calib = json.loads((episodes / "ep_a" / "calibration.json").read_text())
    calib["image_size"] = [256, 192]
    (episodes / "ep_a" / "calibration.json").write_text(json.dumps(calib))
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds"))
    bad = next(x for x in r.episodes if x.episode == "ep_a")
    assert not bad.ok and "128x96" in bad.error and "image_size" in bad.error


def test_workers_two_gives_the_same_outputs(episodes, tmp_path):
    r1 = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "a"))
    r2 = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "b", workers=2))
    assert r1.ok and r2.ok
    assert tree_bytes(r1.cache_dir / "episodes") == tree_bytes(r2.cache_dir / "episodes")


def test_killed_run_resumes_to_byte_identical_outputs(tmp_path):
    spec = SyntheticStereoSpec(width=160, height=120, num_frames=40, fx_px=140.0, disparity_px=12.0)
    write_frame_dir_episode(tmp_path / "in" / "ep", spec)
    clean = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "clean"))
    assert clean.ok
    cache = tmp_path / "killed.cache"
    cmd = [sys.executable, "-m", "flowkit.cli.main", "extract", str(tmp_path / "in"), "--out",
           str(tmp_path / "killed"), "--cache", str(cache), "--no-dataset", "--pipeline", "stereo"]
    # Kill while the disparity entry is being written (its temporary folder exists), then resume.
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    killed_mid_stage = False
    while time.time() < deadline and proc.poll() is None:
        ep = cache / "episodes" / "ep"
        if ep.exists() and any(p.name.startswith(".disparity.tmp-") or p.name.startswith(".depth.tmp-")
                               for p in ep.iterdir()):
            os.kill(proc.pid, signal.SIGKILL)
            killed_mid_stage = True
            break
        time.sleep(0.002)
    proc.wait()
    assert killed_mid_stage, "the run finished before it could be killed; make the episode longer"
    assert not (cache / "episodes/ep/depth/manifest.json").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert tree_bytes(cache / "episodes") == tree_bytes(clean.cache_dir / "episodes")


def test_empty_and_unrecognisable_inputs_are_clear_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty"):
        extract(ExtractOptions(pipeline="stereo", input=tmp_path / "empty", out=tmp_path / "ds"))
    with pytest.raises(InputError):
        extract(ExtractOptions(pipeline="stereo", input=tmp_path / "missing", out=tmp_path / "ds"))
    assert not (tmp_path / "ds").exists()


def test_frame_item_rectifies_the_right_image_only_when_asked():
    from flowkit.etl.runner import _FrameItem

    calls = []

    class Eye:  # stands in for _RightEye: counts the full remaps
        def full(self):
            calls.append(1)
            return np.ones((2, 2))

    item = _FrameItem(Eye())
    item["left"] = np.zeros((2, 2))
    assert "right" in item and "left" in item and "other" not in item
    assert calls == []  # masks and tracking read only the left image: no right remap
    np.testing.assert_array_equal(item["right"], np.ones((2, 2)))
    np.testing.assert_array_equal(item.get("right"), np.ones((2, 2)))
    assert calls == [1] and item.get("other", 5) == 5
    with pytest.raises(KeyError):
        item["other"]


def test_stage_timings_and_threads_option(episodes, tmp_path):
    with pytest.raises(ConfigError, match="threads"):
        ExtractOptions(input=episodes, out=tmp_path / "x", threads=0)
    r = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", threads=1))
    assert r.ok
    disp = next(s for s in r.episodes[0].stages if s.stage == "disparity")
    assert disp.status == "computed" and disp.seconds > 0 and disp.cpu_seconds > 0 and disp.frames > 0


def test_frames_are_decoded_once_when_the_episode_fits_in_memory(episodes):
    from flowkit.calib.loaders import load_calibration
    from flowkit.calib.rectify import compute_rectification
    from flowkit.etl.runner import _FrameFeeder
    from flowkit.io import discover_episodes, open_source

    spec = next(s for s in discover_episodes(episodes) if s.name == "ep_a")
    source = open_source(spec)
    rect = compute_rectification(load_calibration(source.calibration_path()))
    decodes = []
    frames = source.frames
    source.frames = lambda *a, **k: decodes.append(1) or frames(*a, **k)
    n = len(source)

    def passes(feeder):
        return [[(it["left"].copy(), it["right"].copy()) for it in feeder.frames({}, want_images=True)]
                for _ in range(3)]

    kept = passes(_FrameFeeder(source, rect, n, None, memory_bytes=1 << 30))
    assert len(decodes) == 1
    streamed = passes(_FrameFeeder(source, rect, n, None, memory_bytes=0))
    assert len(decodes) == 4
    small = _FrameFeeder(source, rect, n, None, memory_bytes=1000)  # does not fit: streams
    passes(small)
    assert len(decodes) == 7
    for a, b in zip(kept, streamed):
        for (la, ra), (lb, rb) in zip(a, b):
            np.testing.assert_array_equal(la, lb)
            np.testing.assert_array_equal(ra, rb)
    left, right = rect.rectify(next(frames()).left, next(frames()).right)
    np.testing.assert_array_equal(kept[2][0][0], left)
    np.testing.assert_array_equal(kept[2][0][1], right)


def test_out_folder_that_is_no_dataset_is_refused_before_any_stage(episodes, tmp_path):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "todo.txt").write_text("keep me")
    with pytest.raises(InputError, match=r"--out .*notes holds files but no LeRobot dataset"):
        extract(ExtractOptions(input=episodes, out=out))  # the default pipeline writes a dataset
    assert not (default_cache_dir(out) / "episodes").exists()
    assert [p.name for p in out.iterdir()] == ["todo.txt"]
