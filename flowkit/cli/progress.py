"""rich progress bars and summary tables for the CLI (library code never prints)."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text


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
        """Fill a finished episode's bar; a failed one keeps the frames it reached and says ``failed``."""
        if result.episode in self.tasks:
            if result.ok:
                self.progress.update(self.tasks[result.episode], stage="done",
                                     completed=result.num_frames or 1, total=result.num_frames or 1)
            else:
                self.progress.update(self.tasks[result.episode], stage="[red]failed")
        elif not result.ok:  # failed before its first stage reported: still one visible row
            self.tasks[result.episode] = self.progress.add_task(result.episode, total=1, completed=0,
                                                                episode=result.episode, stage="[red]failed")
        self.progress.advance(self.overall)

    def stop(self) -> None:
        self.progress.stop()


def summary_table(report) -> Table:
    """Per-episode summary: frames, stages computed / cached, time, fps, status.

    A failed episode shows ``failed`` with the first line of its error (cut at 120 characters: the full
    error follows the table: ``flowkit extract`` prints it after the tables) and no fps: its stages did not process the
    episode's frames, so frames over their seconds would be meaningless.
    """
    table = Table(title=f"flowkit extract: {len(report.episodes)} episode(s)")
    for col in ("episode", "frames", "computed", "cached", "seconds", "fps", "status"):
        table.add_column(col, justify="right" if col in ("frames", "seconds", "fps") else "left")
    for e in report.episodes:
        computed = [s.stage for s in e.stages if s.status == "computed"]
        cached = [s.stage for s in e.stages if s.status == "cached"]
        compute_s = sum(s.seconds for s in e.stages if s.status == "computed")
        fps = f"{e.num_frames / compute_s:.1f}" if e.ok and compute_s > 0 and e.num_frames else "-"
        if e.ok:
            status = Text("ok", style="green")
        else:
            first = e.error.splitlines()[0] if e.error else ""
            status = Text(f"failed: {first[:120]}{'...' if len(first) > 120 else ''}", style="red")
        table.add_row(Text(e.episode), str(e.num_frames) if e.num_frames else "-", ",".join(computed) or "-",
                      ",".join(cached) or "-", f"{e.seconds:.2f}", fps, status)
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
