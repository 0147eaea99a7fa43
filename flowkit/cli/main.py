"""The ``flowkit`` command line: a thin typer layer over library calls.

Each command parses options into a config and calls one library function; everything the CLI does,
Python can do with the same call. Errors for bad input (:class:`flowkit.errors.FlowkitError`) print one
clear message and exit with status 2; a run where some episode failed exits with status 1.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from flowkit.cli.console import cli_console
from flowkit.errors import FlowkitError

#: The root ``--help`` line (for users; the module docstring above is for developers).
ROOT_HELP = ("flowkit: stereo surgical video -> 3D object-centric contact flow (SurgFlow) -> LeRobot datasets, "
             "a trained generator and robot motion in simulation.")
app = typer.Typer(add_completion=False, no_args_is_help=True, help=ROOT_HELP, pretty_exceptions_enable=False)
console = cli_console(stderr=True)
out_console = cli_console()


def flowkit_version() -> str:
    """The installed distribution's version (``importlib.metadata``), else the package's ``__version__``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("flowkit")
    except PackageNotFoundError:
        from flowkit import __version__

        return __version__


def _print_version(value: bool) -> None:
    if value:
        out_console.print(f"flowkit {flowkit_version()}", highlight=False, markup=False)
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                       help="Print flowkit's version and exit.")) -> None:
    """Root options (the commands are below)."""


def _friendly(fn):
    """Turn FlowkitError into one red line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except FlowkitError as exc:
            # escape: "[u0, v0, u1, v1]" or "[episode ep1]" in a message is text, not rich markup
            console.print(f"[bold red]error:[/] {type(exc).__name__}: {escape(str(exc))}", highlight=False, markup=True)
            raise typer.Exit(2) from None

    return wrapper


@app.command()
@_friendly
def extract(
    input: Path = typer.Argument(..., help="An episode (folder, video, .mcap) or a folder of episodes."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder for the LeRobot dataset."),
    cache: Optional[Path] = typer.Option(None, help="Stage cache folder (default: <out>.flowkit-cache)."),
    pipeline: str = typer.Option("default", help="Pipeline name in pipelines/ or a YAML path."),
    set_: list[str] = typer.Option([], "--set", help="Override, e.g. --set disparity.num_disparities=96."),
    until: Optional[str] = typer.Option(None, help="Stop after this stage."),
    from_stage: Optional[str] = typer.Option(None, "--from", help="Recompute from this stage on."),
    force: bool = typer.Option(False, help="Recompute every stage."),
    workers: Optional[int] = typer.Option(None, help="Episodes processed in parallel processes (default: one per core, at most 8)."),
    threads: Optional[int] = typer.Option(None, help="OpenCV/OpenMP threads per process (default: cores / workers)."),
    frame_memory_mb: int = typer.Option(1024, "--frame-memory-mb",
                                        help="Keep decoded frames in memory up to this many MiB (0: re-decode per stage)."),
    calibration: Optional[Path] = typer.Option(None, help="Calibration file (or scikit-surgery folder) for every episode."),
    calibration_crop: Optional[str] = typer.Option(
        None, "--calibration-crop", metavar="X,Y,W,H",
        help="The video is this crop of the calibrated image (top-left corner and size, calibrated pixels)."),
    calibration_scale: Optional[float] = typer.Option(
        None, "--calibration-scale", help="The video is the calibrated image (after --calibration-crop) resized by this factor."),
    left_topic: Optional[str] = typer.Option(None, help="MCAP left image topic (auto-detected)."),
    right_topic: Optional[str] = typer.Option(None, help="MCAP right image topic (auto-detected)."),
    stamp_tolerance: Optional[float] = typer.Option(None, help="MCAP stereo pairing tolerance, seconds."),
    stamp_offset: Optional[float] = typer.Option(
        None, help="MCAP/ROS bag right-minus-left header stamp offset, seconds (default: estimated)."),
    task: Optional[str] = typer.Option(None, help="Task string for every episode of the dataset."),
    rerun: bool = typer.Option(False, "--rerun", help="Stream every stage to a rerun viewer."),
    save: Optional[Path] = typer.Option(None, "--save", help="Save a rerun recording (.rrd) of every stage."),
    no_dataset: bool = typer.Option(False, "--no-dataset", help="Only fill the stage cache."),
    overlap_write: bool = typer.Option(True, "--overlap-write/--no-overlap-write",
                                       help="Write finished episodes into the dataset while the next ones extract."),
    verify: str = typer.Option("full", help="Cache verification: full (sha256) or size."),
    scene_cuts: str = typer.Option("end", "--scene-cuts",
                                   help="end: an episode ends at its first scene cut, with a warning; off: no check."),
    executor: str = typer.Option("local", help="Where episodes run: local (processes here) or ray (Ray tasks; "
                                               "the cache must be on a filesystem every node shares)."),
    address: Optional[str] = typer.Option(None, help="With --executor ray: 'auto' (this machine's running "
                                                     "cluster) or the head's host:port; default: start Ray here."),
) -> None:
    """Extract contact flow from stereo recordings into a LeRobot dataset (every stage cached, resumable)."""
    from flowkit.calib.adapt import parse_crop
    from flowkit.cli.progress import (
        RichExtractProgress,
        cache_line,
        stage_table,
        stereo_check_table,
        summary_table,
    )
    from flowkit.etl.runner import ExtractOptions, default_workers, resume_command
    from flowkit.etl.runner import extract as run_extract

    opts = ExtractOptions(input=input, out=out, cache=cache, pipeline=pipeline, overrides=tuple(set_),
                          until=until, from_stage=from_stage, force=force,
                          workers=workers if workers is not None else default_workers(),
                          threads=threads, frame_memory_mb=frame_memory_mb,
                          calibration=calibration, left_topic=left_topic, right_topic=right_topic,
                          calibration_crop=parse_crop(calibration_crop) if calibration_crop is not None else None,
                          calibration_scale=calibration_scale,
                          stamp_tolerance_s=stamp_tolerance, stamp_offset_s=stamp_offset,
                          rerun_save=save, rerun_spawn=rerun,
                          write_dataset=not no_dataset, overlap_write=overlap_write,
                          task=task, verify=verify, executor=executor, ray_address=address,
                          scene_cuts=scene_cuts)
    progress = RichExtractProgress(console)
    t0 = time.perf_counter()
    try:
        report = run_extract(opts, progress=progress)
    finally:
        progress.stop()
    wall_s = time.perf_counter() - t0
    out_console.print(summary_table(report))
    check = stereo_check_table(report)
    if check is not None:
        out_console.print(check)
    if any(s.status == "computed" for e in report.episodes for s in e.stages):
        out_console.print(stage_table(report))
    for e in report.episodes:
        for w in e.warnings:
            console.print(f"[yellow]warning[/] {escape(f'[{e.episode}] {w}')}", highlight=False)
    out_console.print(cache_line(report))
    if report.dataset is not None:
        ds = report.dataset
        line = f"dataset: {report.out}"
        if ds.frames_written:
            line += (f"  ({len(ds.written)} episode(s), {ds.frames_written} frames written in {ds.seconds:.1f} s, "
                     f"{ds.frames_per_s:.1f} frames/s")
            if report.dataset_tail_s < ds.seconds - 0.05:  # overlapped with the extraction
                line += (f", beside the extraction; writing added {report.dataset_tail_s:.1f} s after the last "
                         f"episode, {100 * report.dataset_tail_s / max(wall_s, 1e-9):.0f} % of this run)")
            else:
                line += f", {100 * ds.seconds / max(wall_s, 1e-9):.0f} % of this run)"
        elif ds.skipped:
            line += f"  (nothing new: {len(ds.skipped)} episode(s) already in it)"
        out_console.print(line)
    if report.rerun_path is not None:
        out_console.print(f"rerun recording: {report.rerun_path}  (open with: rerun {report.rerun_path})")
    if not report.ok:
        for e in report.failed:
            console.print(f"[bold red]failed[/] {escape(f'{e.episode} ({e.path}): {e.error}')}", highlight=False)
        console.print(f"fix the input(s) above, then resume with:\n  {escape(resume_command(opts))}", highlight=False)
        raise typer.Exit(1)


@app.command()
@_friendly
def inspect(
    path: Path = typer.Argument(..., help="A dataset (--out folder) or a stage cache."),
    what: Optional[str] = typer.Argument(None, help="'episode' to view one episode."),
    index: Optional[str] = typer.Argument(None, help="Episode index (0-based) or name."),
    stage: list[str] = typer.Option([], "--stage", help="Only these stages (cache view)."),
    save: Optional[Path] = typer.Option(None, "--save", help="Write an .rrd instead of spawning a viewer."),
) -> None:
    """Show extracted outputs without recomputing: a summary, or one episode in rerun."""
    from flowkit.viz.inspect import inspect_path

    if what is not None and what != "episode":
        raise typer.BadParameter(f"expected 'episode', got {what!r}: flowkit inspect PATH episode 3")
    if what == "episode" and index is None:
        raise typer.BadParameter("give an episode index or name: flowkit inspect PATH episode 3")
    result = inspect_path(path, episode=index, stages=tuple(stage), save=save)
    if result.table is not None:
        out_console.print(result.table)
    if result.rrd is not None:
        out_console.print(f"rerun recording: {result.rrd}  (open with: rerun {result.rrd})")


@app.command()
def stages() -> None:
    """List the registered stage implementations and their config fields."""
    import dataclasses

    from rich.table import Table

    from flowkit.etl.registry import available, get_stage

    table = Table(title="registered stages")
    for col in ("stage", "impl", "version", "config (default)"):
        table.add_column(col)
    for name, impl in available():
        cls = get_stage(name, impl)
        fields = ", ".join(f"{f.name}={f.default!r}" for f in dataclasses.fields(cls.config_cls))
        table.add_row(name, impl, cls.version, fields)
    out_console.print(table)


def _register_optional_commands() -> None:
    """Commands whose modules may be absent in a partial install register when importable."""
    import importlib

    for mod in ("flowkit.cli.dataset_cmds", "flowkit.cli.train_cmds", "flowkit.cli.sim_cmds",
                "flowkit.cli.deploy_cmds", "flowkit.cli.eval_cmds"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
            continue
        m.register(app, _friendly)


_register_optional_commands()


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
