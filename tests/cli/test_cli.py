"""The thin CLI: exit codes and messages for good and bad input."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib.metadata import version

from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

runner = CliRunner()
SPEC = SyntheticStereoSpec(width=96, height=72, num_frames=3, fx_px=80.0)


def test_extract_then_inspect(tmp_path):
    write_frame_dir_episode(tmp_path / "in" / "ep", SPEC)
    r = runner.invoke(app, ["extract", str(tmp_path / "in"), "--out", str(tmp_path / "ds"), "--pipeline", "stereo",
                            "--threads", "1"])
    assert r.exit_code == 0, r.output
    assert "ok" in r.output
    # where the time went: one row per computed stage
    assert "stage times" in r.output and all(s in r.output for s in ("rectify", "disparity", "depth"))
    # the calibration check of the stereo pipeline, and what the cache holds (issue 13 §1, §5)
    assert "stereo check" in r.output and "row residual" in r.output.replace("\n", " ")
    assert "for these 1 episode(s)" in r.output and "MB per frame" in r.output
    r = runner.invoke(app, ["extract", str(tmp_path / "in"), "--out", str(tmp_path / "ds"), "--pipeline", "stereo",
                            "--threads", "0"])
    assert r.exit_code == 2 and "threads" in r.output
    r = runner.invoke(app, ["inspect", str(tmp_path / "ds")])
    assert r.exit_code == 0 and "ep" in r.output and "disparity" in r.output
    rrd = tmp_path / "ep.rrd"
    r = runner.invoke(app, ["inspect", str(tmp_path / "ds"), "episode", "0", "--stage", "disparity", "--save", str(rrd)])
    assert r.exit_code == 0, r.output
    assert rrd.exists() and rrd.stat().st_size > 1000
    r = runner.invoke(app, ["inspect", str(tmp_path / "ds"), "episode", "5", "--save", str(rrd)])
    assert r.exit_code == 2 and "out of range" in r.output


def test_bad_input_exit_code_and_message(tmp_path):
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["extract", str(tmp_path / "empty"), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2
    assert "InputError" in r.output and str(tmp_path / "empty") in r.output.replace("\n", "")
    r = runner.invoke(app, ["extract", str(tmp_path / "empty"), "--out", str(tmp_path / "ds"), "--pipeline", "stereo", "--set", "disparity.block_size=4"])
    assert r.exit_code == 2 and "block_size" in r.output


def test_failed_episode_exit_code_and_resume_hint(tmp_path):
    write_frame_dir_episode(tmp_path / "in" / "good", SPEC)
    write_frame_dir_episode(tmp_path / "in" / "bad", SPEC)
    (tmp_path / "in" / "bad" / "calibration.json").write_text("{not json")
    r = runner.invoke(app, ["extract", str(tmp_path / "in"), "--out", str(tmp_path / "ds"), "--pipeline", "stereo"])
    assert r.exit_code == 1
    out = r.output.replace("\n", "")
    assert "calibration.json" in out and "resume with" in out


def test_stages_lists_the_registry():
    r = runner.invoke(app, ["stages"])
    assert r.exit_code == 0 and "sgbm" in r.output


def test_square_brackets_in_messages_are_printed(tmp_path):
    """Rich markup ate "[u0, v0, u1, v1]": the message read "is not  with u0 < u1"."""
    import json

    write_frame_dir_episode(tmp_path / "in" / "ep", SPEC)
    (tmp_path / "in" / "ep" / "prompts.json").write_text(json.dumps(
        {"object": {"points": [[40, 36]], "box": [60, 20, 18, 52]}}))  # inverted: u0 > u1
    r = runner.invoke(app, ["extract", str(tmp_path / "in"), "--out", str(tmp_path / "ds"), "--until", "rectify",
                            "--threads", "1"])
    assert r.exit_code == 1, r.output
    failed = "".join(r.output[r.output.index("failed ep ("):].split())  # the failure line, wrapped by rich
    assert "isnot[u0,v0,u1,v1]withu0<u1" in failed and "[60,20,18,52]" in failed


def test_square_brackets_in_flowkit_errors_are_printed(tmp_path):
    bad = tmp_path / "[take 1]"
    r = runner.invoke(app, ["extract", str(bad), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2 and "".join(f"{bad}: input not found".split()) in "".join(r.output.split()), r.output


def test_version_and_python_dash_m():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"flowkit {version('flowkit')}"
    proc = subprocess.run([sys.executable, "-m", "flowkit", "--version"], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == f"flowkit {version('flowkit')}", proc.stderr


def test_help_keeps_its_defaults_and_speaks_to_users():
    root = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert "contact flow" in root.output and "thin typer layer" not in root.output  # not the developer docstring
    extract_help = runner.invoke(app, ["extract", "--help"], env={"COLUMNS": "200"}).output
    # rich used to read "[default: ...]" as markup and print "Stage cache folder ."
    assert "<out>.flowkit-cache" in extract_help and "cores / workers" in extract_help
    assert not re.search(r"folder \.|processes \.|process \.", extract_help)
