"""rich progress bars and summary tables for the CLI (library code never prints)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table


class RichExtractProgress:
    """One bar per episode, showing the stage it is in and the frames done."""

    def __init__(self, console: Console):
        self.console = console
        self.progress = Progress(
            TextColumn("[bold]{task.fields[episode]}"), TextColumn("{task.fields[stage]:<11}"),
            BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, transient=False)
        self.tasks: dict[str, int] = {}
        self.overall = None

    def start(self, episodes: list[str], stages: list[str]) -> None:
        self.progress.start()
        self.overall = self.progress.add_task("all", total=len(episodes), episode="episodes", stage="")
        self.stages = stages

    def update(self, episode: str, stage: str, done: int, total: int) -> None:
        if episode not in self.tasks:
            self.tasks[episode] = self.progress.add_task(episode, total=total, episode=episode, stage=stage)
        self.progress.update(self.tasks[episode], completed=done, total=total, stage=stage)

    def episode_done(self, result) -> None:
        if result.episode in self.tasks:
            self.progress.update(self.tasks[result.episode], stage="done" if result.ok else "[red]failed",
                                 completed=result.num_frames or 1, total=result.num_frames or 1)
        self.progress.advance(self.overall)

    def stop(self) -> None:
        self.progress.stop()


def summary_table(report) -> Table:
    """Per-episode summary: frames, stages computed / cached, time, status."""
    table = Table(title=f"flowkit extract: {len(report.episodes)} episode(s)")
    for col in ("episode", "frames", "computed", "cached", "seconds", "fps", "status"):
        table.add_column(col, justify="right" if col in ("frames", "seconds", "fps") else "left")
    for e in report.episodes:
        computed = [s.stage for s in e.stages if s.status == "computed"]
        cached = [s.stage for s in e.stages if s.status == "cached"]
        compute_s = sum(s.seconds for s in e.stages if s.status == "computed")
        fps = f"{e.num_frames / compute_s:.1f}" if compute_s > 0 and e.num_frames else "-"
        status = "[green]ok" if e.ok else f"[red]failed: {e.error.splitlines()[0][:120] if e.error else ''}"
        table.add_row(e.episode, str(e.num_frames), ",".join(computed) or "-", ",".join(cached) or "-",
                      f"{e.seconds:.2f}", fps, status)
    return table


def stage_table(report) -> Table:
    """Where the time went: per computed stage, wall and CPU milliseconds per frame over all episodes."""
    table = Table(title="stage times (computed stages, all episodes)")
    for col in ("stage", "episodes", "frames", "wall s", "cpu s", "wall ms/frame", "cpu ms/frame"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    totals: dict[str, list[float]] = {}
    for e in report.episodes:
        for s in e.stages:
            if s.status != "computed":
                continue
            t = totals.setdefault(s.stage, [0, 0, 0.0, 0.0])
            t[0] += 1
            t[1] += e.num_frames
            t[2] += s.seconds
            t[3] += s.cpu_seconds
    for stage, (n, frames, wall, cpu) in totals.items():
        per = (lambda x: f"{1e3 * x / frames:.1f}") if frames else (lambda x: "-")
        table.add_row(stage, str(n), str(frames), f"{wall:.2f}", f"{cpu:.2f}", per(wall), per(cpu))
    return table
