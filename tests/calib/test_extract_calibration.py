"""``flowkit extract`` with calibrations that do not match the video as is: resized, cropped, sizeless."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from flowkit.calib import StereoCalibration, load_calibration
from flowkit.cli.main import app
from flowkit.errors import ConfigError
from flowkit.etl.runner import ExtractOptions, extract, resume_command
from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

SPEC = SyntheticStereoSpec(width=128, height=96, num_frames=2, fx_px=110.0, disparity_px=10.0)


@pytest.fixture
def episode(tmp_path: Path) -> tuple[Path, StereoCalibration]:
    """A 128x96 two-frame episode and its own (true) calibration."""
    root = write_frame_dir_episode(tmp_path / "in" / "ep", SPEC)
    return tmp_path / "in", load_calibration(root / "calibration.json")


def _run(inp: Path, out: Path, **kw):
    report = extract(ExtractOptions(pipeline="stereo", input=inp, out=out, until="rectify", **kw))
    (ep,) = report.episodes
    return report, ep


def _used_calibration(report) -> dict:
    return json.loads((report.cache_dir / "episodes" / "ep" / "episode.json").read_text())["calibration"]


def test_a_full_resolution_calibration_with_calibration_scale(episode, tmp_path: Path) -> None:
    inp, true = episode
    full = true.scaled(256, 192).save(tmp_path / "full.json")  # calibrated at twice the video's size
    _, ep = _run(inp, tmp_path / "ds0", calibration=full)
    assert not ep.ok and "episode ep left image is 128x96 but calibration says 256x192" in ep.error
    assert "the calibration is 256x192, the video 128x96: if the video was resized after calibration, pass " \
        "--calibration-scale 0.5" in ep.error
    report, ep = _run(inp, tmp_path / "ds1", calibration=full, calibration_scale=0.5)
    assert ep.ok, ep.error
    used = _used_calibration(report)
    np.testing.assert_allclose(used["left"]["K"], true.K1, atol=1e-12)  # exactly the video's calibration
    assert used["image_size"] == [128, 96]


def test_a_calibration_made_before_a_crop_with_calibration_crop(episode, tmp_path: Path) -> None:
    inp, true = episode
    d = true.to_dict()
    for eye in ("left", "right"):
        d[eye]["K"][0][2] += 16  # the video is the window at (16, 12) of a 160x120 calibrated image
        d[eye]["K"][1][2] += 12
    d["image_size"] = [160, 120]
    path = tmp_path / "uncropped.json"
    path.write_text(json.dumps(d))
    _, ep = _run(inp, tmp_path / "ds0", calibration=path)
    assert not ep.ok and "--calibration-crop X,Y,128,96 with X,Y its top-left corner in the calibrated image " \
        "(16,12 if it was centred)" in ep.error
    report, ep = _run(inp, tmp_path / "ds1", calibration=path, calibration_crop=(16, 12, 128, 96))
    assert ep.ok, ep.error
    used = _used_calibration(report)
    np.testing.assert_allclose(used["left"]["K"], true.K1, atol=1e-12)
    np.testing.assert_allclose(used["right"]["K"], true.K2, atol=1e-12)
    # The rectified frames are the ones the true calibration gives (same fingerprint, same cache key).
    assert StereoCalibration.from_dict(used).fingerprint() == true.fingerprint()


def _write_sizeless_opencv(path: Path, calib: StereoCalibration) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M_l", calib.K1), ("D_l", calib.D1.reshape(1, -1)), ("M_r", calib.K2),
                       ("D_r", calib.D2.reshape(1, -1)), ("R", calib.R), ("T", calib.T.reshape(3, 1))):
        fs.write(key, value)
    fs.release()
    return path


def test_a_file_without_image_size_takes_the_recordings_with_a_warning(episode, tmp_path: Path) -> None:
    inp, true = episode
    path = _write_sizeless_opencv(tmp_path / "nosize.yaml", true)
    report, ep = _run(inp, tmp_path / "ds", calibration=path)
    assert ep.ok, ep.error
    assert f"{path} gives no image size; using 128x96 from the recording ep (128x96 left image)" in " ".join(ep.warnings)
    assert _used_calibration(report)["image_size"] == [128, 96]
    # With --calibration-scale the assumed calibrated size is the video's divided by the scale.
    path = _write_sizeless_opencv(tmp_path / "nosize_full.yaml", true.scaled(256, 192))
    report, ep = _run(inp, tmp_path / "ds2", calibration=path, calibration_scale=0.5)
    assert ep.ok, ep.error
    assert "using 256x192 from the recording ep (128x96 left image, with --calibration-scale 0.5 undone)" \
        in " ".join(ep.warnings)
    np.testing.assert_allclose(_used_calibration(report)["left"]["K"], true.K1, atol=1e-12)


def test_options_resume_command_and_cli(episode, tmp_path: Path) -> None:
    inp, _ = episode
    opts = ExtractOptions(input=inp, out=tmp_path / "ds", calibration_crop=(0, 32, 1280, 960), calibration_scale=0.5)
    assert "--calibration-crop 0,32,1280,960 --calibration-scale 0.5" in resume_command(opts)
    with pytest.raises(ConfigError, match="calibration_scale"):
        ExtractOptions(input=inp, out=tmp_path / "ds", calibration_scale=0.0)
    res = CliRunner().invoke(app, ["extract", str(inp), "--out", str(tmp_path / "ds"), "--calibration-crop", "1,2"])
    assert res.exit_code == 2
    assert "--calibration-crop is '1,2'; give X,Y,W,H" in " ".join(res.output.split())


def test_a_scikit_surgery_calibration_beside_the_recording_is_found(tmp_path: Path) -> None:
    """The scikit-surgery text layout next to the frames is found like calibration.json (no --calibration)."""
    from flowkit.io.paths import find_calibration
    from flowkit.testing.synthetic import calibration_dict

    from .test_loaders import write_sksurgery

    spec = SyntheticStereoSpec(width=96, height=72, num_frames=2, fx_px=80.0)
    ep = write_frame_dir_episode(tmp_path / "in" / "ep", spec)
    rig = StereoCalibration.from_dict(calibration_dict(spec), source="test")
    (ep / "calibration.json").unlink()
    write_sksurgery(ep, rig)
    assert find_calibration(ep) == ep / "calib.l2r.txt"
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="rectify"))
    (e,) = r.episodes
    assert e.ok, e.error
    info = json.loads((r.cache_dir / "episodes" / "ep" / "episode.json").read_text())
    assert info["calibration_source"].endswith("calib.*.txt")
    assert any("no image size" in w and "96x72" in w for w in e.warnings), e.warnings
