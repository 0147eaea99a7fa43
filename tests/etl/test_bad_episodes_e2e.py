"""One folder, one good episode beside one bad episode of each kind, through the whole default pipeline: every bad
one is reported with its reason and skipped, the good one is written (issue: one bad episode stops the others)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from flowkit.dataset.reader import load_dataset
from flowkit.etl.runner import ExtractOptions, extract


def test_bad_episodes_are_reported_and_skipped_beside_a_good_one(tmp_path: Path):
    from flowkit.sim.record import RecordConfig, record

    src = tmp_path / "rec"
    record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=1, out=src, seed=0, resolution=(320, 240)))
    good = next(src.iterdir())
    videos = tmp_path / "videos"
    videos.mkdir()
    shutil.copytree(good, videos / "a_good")
    # prompts with a misspelled key ("tool" for "tools")
    shutil.copytree(good, videos / "b_bad_prompts")
    p = json.loads((good / "prompts.json").read_text())
    p["tool"] = p.pop("tools")
    (videos / "b_bad_prompts" / "prompts.json").write_text(json.dumps(p))
    # empty left/ and right/ frame folders
    empty = videos / "c_empty_frames"
    (empty / "left").mkdir(parents=True)
    (empty / "right").mkdir()
    shutil.copy(good / "calibration.json", empty)
    shutil.copy(good / "prompts.json", empty)
    # a single stereo frame
    single = videos / "d_single_frame"
    (single / "left").mkdir(parents=True)
    (single / "right").mkdir()
    cap_l, cap_r = cv2.VideoCapture(str(good / "left.mp4")), cv2.VideoCapture(str(good / "right.mp4"))
    ok_l, fl = cap_l.read()
    ok_r, fr = cap_r.read()
    assert ok_l and ok_r
    cv2.imwrite(str(single / "left" / "000000.png"), fl)
    cv2.imwrite(str(single / "right" / "000000.png"), fr)
    shutil.copy(good / "calibration.json", single)
    shutil.copy(good / "prompts.json", single)
    # an empty episode folder
    (videos / "e_empty").mkdir()

    report = extract(ExtractOptions(input=videos, out=tmp_path / "ds", threads=1, workers=1))
    by_name = {e.episode: e for e in report.episodes}
    assert by_name["a_good"].ok, by_name["a_good"].error
    for name, why in (("b_bad_prompts", "tools"), ("c_empty_frames", ""), ("d_single_frame", "frame"),
                      ("e_empty", "")):
        assert name in by_name, f"{name} vanished from the report: {sorted(by_name)}"
        assert not by_name[name].ok and by_name[name].error, name
        assert why in by_name[name].error, (name, by_name[name].error)
    ds = load_dataset(tmp_path / "ds")
    assert ds.meta.total_episodes == 1
    assert np.isfinite(np.asarray(ds[0]["observation.pointcloud"])).all()
