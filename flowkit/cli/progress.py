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


def cache_line(report) -> str:
    """``stage cache: DIR (X MB for these N episodes, Y MB per frame)``: what the cache holds for this run."""
    from flowkit.etl.cache import StageCache

    cache = StageCache(report.cache_dir)
    total = sum(cache.episode_bytes(e.episode) for e in report.episodes)
    frames = sum(e.num_frames for e in report.episodes if e.num_frames)
    per = f", {total / frames / 1e6:.3f} MB per frame" if frames else ""
    return f"stage cache: {report.cache_dir}  ({total / 1e6:.1f} MB for these {len(report.episodes)} episode(s){per})"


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


STEREO_CHECK_COLUMNS = (
    ("valid %", lambda m: m.get("valid_fraction"), lambda v: f"{100 * v:.1f}"),
    ("depth mm p5/p50/p95", lambda m: (m.get("depth_mm_p5"), m.get("depth_mm_p50"), m.get("depth_mm_p95")),
     lambda v: "/".join(f"{x:.0f}" for x in v)),
    ("disparity px p5/p95", lambda m: (m.get("disparity_px_p5"), m.get("disparity_px_p95")),
     lambda v: "/".join(f"{x:.1f}" for x in v)),
    ("search px", lambda m: (m.get("min_disparity_px"), m.get("num_disparities")),
     lambda v: f"{v[0]}-{v[0] + v[1] - 1}"),
    ("row residual px p50/p95", lambda m: (m.get("vertical_residual_px_median"), m.get("vertical_residual_px_p95")),
     lambda v: "/".join(f"{x:.2f}" for x in v)),
    ("pose rot / dir deg", lambda m: (m.get("rotation_error_deg"), m.get("translation_direction_error_deg")),
     lambda v: "/".join(f"{x:.2f}" for x in v)),
    ("neg. disp. %", lambda m: m.get("negative_disparity_fraction"), lambda v: f"{100 * v:.0f}"),
    ("matches", lambda m: m.get("matches"), lambda v: f"{v:.0f}"),
)
"""The stereo check table's columns: name, value from the merged disparity + stereo_check meta, format."""


def stereo_check_table(report) -> Table | None:
    """Per-episode calibration check (``--pipeline stereo``): valid fraction, depth and disparity percentiles,
    the disparity search range, the rectified rows' residual, the relative-pose error, negative disparities.

    None when no episode ran the ``stereo_check`` stage.
    """
    rows = []
    for e in report.episodes:
        metas = {s.stage: s.meta for s in e.stages}
        if "stereo_check" not in metas:
            continue
        merged = {**metas.get("disparity", {}), **metas["stereo_check"]}
        cells = []
        for _, get, fmt in STEREO_CHECK_COLUMNS:
            v = get(merged)
            missing = v is None or (isinstance(v, tuple) and any(x is None for x in v))
            cells.append("-" if missing else fmt(v))
        rows.append((e.episode, cells))
    if not rows:
        return None
    table = Table(title="stereo check (does the calibration fit the images?)")
    table.add_column("episode")
    for name, _, _ in STEREO_CHECK_COLUMNS:
        table.add_column(name, justify="right")
    for episode, cells in rows:
        table.add_row(Text(episode), *cells)
    return table


class RichRecordProgress:
    """``flowkit sim record``'s bars: one for the episodes, one per episode with the frames simulated so far
    (of ``max_frames`` when capped; the expert's script decides otherwise) and its stage. Call it with each
    :class:`flowkit.sim.record.RecordProgress` between :meth:`start` and :meth:`stop` (:func:`rich_record_progress`)."""

    def __init__(self, console: Console):
        self.progress = Progress(
            TextColumn("[bold]{task.fields[episode]}"), TextColumn("{task.fields[stage]:<10}"),
            BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[unit]}"), TimeElapsedColumn(),
            console=console, transient=False)
        self.overall: int | None = None
        self.tasks: dict[str, int] = {}

    def start(self) -> None:
        self.progress.start()

    def stop(self) -> None:
        self.progress.stop()

    def __call__(self, event) -> None:
        if self.overall is None:
            self.overall = self.progress.add_task("episodes", total=event.episodes_total, episode="episodes",
                                                  stage="", unit="")
        if event.episode not in self.tasks:
            self.tasks[event.episode] = self.progress.add_task(event.episode, total=event.max_frames,
                                                               episode=event.episode, stage=event.stage, unit="frames")
        total = event.frames if event.stage == "done" else event.max_frames
        self.progress.update(self.tasks[event.episode], completed=event.frames, total=total, stage=event.stage)
        self.progress.update(self.overall, completed=event.episodes_done)


def rich_record_progress(console: Console):
    """A context manager giving the :class:`RichRecordProgress` that ``flowkit sim record`` passes to
    :func:`flowkit.sim.record.record` as ``progress``; the bars stop (and stay printed) on exit, also on error."""
    from contextlib import contextmanager

    @contextmanager
    def bars():
        display = RichRecordProgress(console)
        display.start()
        try:
            yield display
        finally:
            display.stop()

    return bars()
