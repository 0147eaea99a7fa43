"""`flowkit sim record` end to end: the progress display and the summary table, with parallel workers."""

from __future__ import annotations

from rich.console import Console
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.cli.progress import rich_record_progress
from flowkit.sim.record import RecordProgress

runner = CliRunner()


def _event(episode: str, stage: str, frames: int, done: int) -> RecordProgress:
    return RecordProgress(episode=episode, seed=0, stage=stage, frames=frames, max_frames=None,
                          episodes_done=done, episodes_total=2)


def test_rich_record_progress_draws_frames_and_episodes():
    console = Console(record=True, width=120, force_terminal=False)
    with rich_record_progress(console) as bars:
        for event in (_event("a", "simulating", 0, 0), _event("a", "simulating", 7, 0),
                      _event("a", "writing", 9, 0), _event("a", "done", 9, 1), _event("b", "simulating", 3, 1)):
            bars(event)
        a = bars.progress.tasks[bars.tasks["a"]]
        b = bars.progress.tasks[bars.tasks["b"]]
        overall = bars.progress.tasks[bars.overall]
        assert (a.completed, a.total, a.fields["stage"]) == (9, 9, "done")  # a finished bar is full
        assert (b.completed, b.total) == (3, None)  # the expert's script decides the length
        assert (overall.completed, overall.total) == (1, 2)
    text = console.export_text()
    assert "episodes" in text and "frames" in text


def test_sim_record_with_workers_prints_the_table(tmp_path):
    r = runner.invoke(app, ["sim", "record", "--task", "needle_handover", "--episodes", "2", "--workers", "2",
                            "--resolution", "96x72", "--max-frames", "3", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "successful demonstrations" in r.output
    # the workers' reports crossed the process boundary: both episodes' bars end full, with their frames
    assert r.output.count("3/3 frames") == 2 and "2/2" in r.output, r.output
    assert "needle_handover_dvrk_00000" in r.output and "needle_handover_dvrk_00001" in r.output
    for seed in (0, 1):
        assert (tmp_path / f"needle_handover_dvrk_{seed:05d}" / "gt" / "outcome.json").is_file()
