"""flowkit extract after a failure: the printed resume command runs as printed; failed rows say failed."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

from rich.console import Console

from flowkit.cli.progress import RichExtractProgress, summary_table
from flowkit.etl.runner import EpisodeResult, ExtractOptions, ExtractReport, StageRun, default_workers, resume_command
from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

SPEC = SyntheticStereoSpec(width=96, height=72, num_frames=3, fx_px=80.0)
FLOWKIT = [sys.executable, "-m", "flowkit.cli.main"]


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "1000", "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_printed_resume_command_keeps_the_users_options_and_resumes(tmp_path):
    write_frame_dir_episode(tmp_path / "in" / "good", SPEC)
    write_frame_dir_episode(tmp_path / "in" / "bad", SPEC)
    calib = (tmp_path / "in" / "bad" / "calibration.json").read_bytes()
    (tmp_path / "in" / "bad" / "calibration.json").write_text("{not json")
    user = ["extract", "in", "--out", "my out", "--pipeline", "stereo", "--from", "disparity",
            "--task", "lift the tissue", "--left-topic", "/cam/left", "--right-topic", "/cam/right",
            "--stamp-tolerance", "0.02", "--no-dataset", "--threads", "1"]
    r = _run(FLOWKIT + user, tmp_path)
    assert r.returncode == 1, r.stderr
    printed = r.stderr.split("resume with:\n", 1)[1].strip().splitlines()[0].strip()
    argv = shlex.split(printed)
    assert argv[:2] == ["flowkit", "extract"]
    for option in user[2:]:
        assert option in argv, (option, printed)
    assert "--workers" not in argv  # the user never gave it
    # fix the input, then run the command exactly as printed (only `flowkit` spelled as this Python)
    (tmp_path / "in" / "bad" / "calibration.json").write_bytes(calib)
    r = _run(FLOWKIT + argv[1:], tmp_path)
    assert r.returncode == 0, r.stderr + r.stdout
    assert (tmp_path / "my out.flowkit-cache" / "episodes" / "bad" / "depth" / "manifest.json").is_file()


def test_resume_command_repeats_workers_only_when_given():
    base = dict(input=Path("my in"), out=Path("ds"))
    assert resume_command(ExtractOptions(**base, workers=default_workers())) == "flowkit extract 'my in' --out ds"
    assert "--workers 9" in resume_command(ExtractOptions(**base, workers=9))
    cmd = resume_command(ExtractOptions(**base, workers=default_workers(), force=True, overlap_write=False,
                                        verify="size", frame_memory_mb=0))
    assert shlex.split(cmd)[5:] == ["--force", "--frame-memory-mb", "0", "--verify", "size", "--no-overlap-write"]


def _report(tmp_path, error: str) -> ExtractReport:
    failed = EpisodeResult(episode="ep_bad", path="/in/ep_bad", ok=False, num_frames=64, error=error,
                           stages=[StageRun("rectify", "computed", seconds=0.0098, frames=64)])
    good = EpisodeResult(episode="ep_good", path="/in/ep_good", ok=True, num_frames=64,
                         stages=[StageRun("rectify", "computed", seconds=2.0, frames=64)])
    return ExtractReport(episodes=[good, failed], cache_dir=tmp_path, out=tmp_path, pipeline={})


def test_failed_row_says_failed_without_fps_and_keeps_brackets(tmp_path):
    error = "stage disparity: box [10, 20] is empty " + "x" * 200
    console = Console(record=True, width=400)
    console.print(summary_table(_report(tmp_path, error)))
    rows = {line.split("│")[1].strip(): line for line in console.export_text().splitlines() if "ep_" in line}
    assert "32.0" in rows["ep_good"] and "ok" in rows["ep_good"]  # 64 frames in 2 s
    assert "6530" not in rows["ep_bad"] and "failed: stage disparity: box [10, 20] is empty" in rows["ep_bad"]
    cells = [c.strip() for c in rows["ep_bad"].split("│")]
    assert cells[6] == "-"  # fps
    assert rows["ep_bad"].rstrip("│ ").endswith("...")


def test_failed_bar_does_not_fill(tmp_path):
    console = Console(record=True, width=200)
    progress = RichExtractProgress(console)
    progress.start(["ep_good", "ep_bad"], ["rectify"])
    progress.update("ep_bad", "disparity", 5, 64)
    progress.update("ep_good", "rectify", 64, 64)
    report = _report(tmp_path, "boom")
    for res in report.episodes:
        progress.episode_done(res)
    progress.episode_done(EpisodeResult(episode="ep_early", path="/x", ok=False, error="no calibration"))
    tasks = {t.description: t for t in progress.progress.tasks}
    progress.stop()
    assert tasks["ep_good"].completed == tasks["ep_good"].total == 64
    assert tasks["ep_bad"].completed == 5 and tasks["ep_bad"].fields["stage"] == "[red]failed"
    assert tasks["ep_early"].completed == 0 and tasks["ep_early"].fields["stage"] == "[red]failed"
