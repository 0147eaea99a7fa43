"""Every input form through `extract --until depth`: same disparity as the frame-folder reference."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowkit.calib.ros import CameraInfoFields
from flowkit.errors import InputError
from flowkit.etl.cache import load_array
from flowkit.etl.runner import ExtractOptions, extract
from flowkit.io.mcap import write_stereo_mcap
from flowkit.io.writers import write_sbs_video, write_video_pair
from flowkit.testing.synthetic import SyntheticStereoSpec, calibration_dict, disparity_field, render_frames

SPEC = SyntheticStereoSpec(width=128, height=96, num_frames=5, fx_px=110.0, disparity_px=10.0)


def _infos(spec: SyntheticStereoSpec):
    K = np.array(calibration_dict(spec)["left"]["K"])
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -spec.fx_px * spec.baseline_m
    common = dict(width=spec.width, height=spec.height, K=K, D=np.zeros(5), R=np.eye(3))
    return CameraInfoFields(P=P1, frame_id="left", **common), CameraInfoFields(P=P2, frame_id="right", **common)


def _median_disparity_error(report, episode):
    d = np.asarray(load_array(report.cache_dir / f"episodes/{episode}/disparity/disparity_px"))
    return float(np.nanmedian(np.abs(d[0][:, 70:] - disparity_field(SPEC)[:, 70:])))


@pytest.mark.parametrize("form", ["video_pair", "sbs", "mcap"])
def test_each_input_form_extracts(tmp_path, form):
    frames = render_frames(SPEC)
    d = tmp_path / "in" / "ep"
    d.mkdir(parents=True)
    if form == "video_pair":
        write_video_pair(d, [f[0] for f in frames], [f[1] for f in frames], SPEC.fps)
        (d / "calibration.json").write_text(json.dumps(calibration_dict(SPEC)))
    elif form == "sbs":
        write_sbs_video(d / "stereo_sbs.mp4", [f[0] for f in frames], [f[1] for f in frames], SPEC.fps)
        (d / "calibration.json").write_text(json.dumps(calibration_dict(SPEC)))
    else:
        li, ri = _infos(SPEC)
        write_stereo_mcap(d / "ep.mcap", [(t / SPEC.fps, l, r) for t, (l, r) in enumerate(frames)],
                          left_info=li, right_info=ri, compressed=False)
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="depth"))
    assert r.ok, r.episodes[0].error
    assert r.episodes[0].num_frames == SPEC.num_frames
    # Lossy codecs move a few pixels; the disparity must stay sub-pixel.
    assert _median_disparity_error(r, "ep") < 0.5


def test_mismatched_frame_counts_fail_that_episode_only(tmp_path):
    frames = render_frames(SPEC)
    bad = tmp_path / "in" / "bad"
    write_video_pair(bad, [f[0] for f in frames], [f[1] for f in frames[:3]], SPEC.fps)
    (bad / "calibration.json").write_text(json.dumps(calibration_dict(SPEC)))
    good = tmp_path / "in" / "good"
    write_video_pair(good, [f[0] for f in frames], [f[1] for f in frames], SPEC.fps)
    (good / "calibration.json").write_text(json.dumps(calibration_dict(SPEC)))
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="depth"))
    res = {e.episode: e for e in r.episodes}
    assert res["good"].ok and not res["bad"].ok
    assert "5" in res["bad"].error and "3" in res["bad"].error and "left" in res["bad"].error
    assert not (r.cache_dir / "episodes/bad/disparity/manifest.json").exists()


def test_unrecognisable_folder(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "notes.txt").write_text("hello")
    with pytest.raises(InputError):
        extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds"))


def test_the_pairing_of_an_offset_mcap_is_recorded_for_rereading(tmp_path):
    """A right eye trailing by 1.2 frame periods is paired on the estimated offset; episode.json records it, so
    the dataset writer and inspect (which re-open the recording from it) pair the frames the same way."""
    from flowkit.io import discover_episodes, open_source

    frames = render_frames(SPEC)
    d = tmp_path / "in" / "ep"
    d.mkdir(parents=True)
    li, ri = _infos(SPEC)
    write_stereo_mcap(d / "ep.mcap", [(t / SPEC.fps, l, r) for t, (l, r) in enumerate(frames)],
                      left_info=li, right_info=ri, compressed=False, right_stamp_offset_s=1.2 / SPEC.fps)
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="depth"))
    assert r.ok, r.episodes[0].error
    info = json.loads((r.cache_dir / "episodes" / "ep" / "episode.json").read_text())
    assert info["stamp_offset_s"] == pytest.approx(0.12, abs=1e-6) and info["stamp_tolerance_s"] is None
    again = open_source(discover_episodes(d)[0], stamp_offset_s=info["stamp_offset_s"],
                        stamp_tolerance_s=info["stamp_tolerance_s"])
    first = next(iter(again.frames()))
    np.testing.assert_array_equal(first.right, frames[0][1])  # the right frame stamped 120 ms later
    assert _median_disparity_error(r, "ep") < 0.5
