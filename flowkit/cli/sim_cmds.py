"""``flowkit sim record``, ``flowkit sim view`` and ``flowkit sim dataset``: the pybullet simulator's
demonstrations, scenes and true-label datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"--resolution must look like 640x480, got {text!r}") from None
    return w, h


def register(app: typer.Typer, friendly) -> None:
    """Add the ``sim`` command group to the CLI."""
    sim = typer.Typer(no_args_is_help=True, help="pybullet simulator: record demonstrations, view scenes.")
    app.add_typer(sim, name="sim")

    @sim.command("record")
    @friendly
    def record_cmd(
        task: str = typer.Option(..., help="single_reveal, bimanual_reveal, needle_pickup or needle_handover."),
        robot: str = typer.Option("dvrk", help="dvrk or lapsurgie."),
        episodes: int = typer.Option(1, help="Number of demonstrations (seeds seed, seed+1, ...)."),
        out: Path = typer.Option(Path("videos"), "--out", "-o", help="Output folder, one sub-folder per episode."),
        seed: int = typer.Option(0, help="First seed."),
        resolution: str = typer.Option("640x480", help="Per-eye resolution WIDTHxHEIGHT."),
        format: str = typer.Option("mp4", help="mp4 (left.mp4 + right.mp4) or mcap (ROS 2 bag)."),
        workers: int = typer.Option(1, help="Episodes recorded in parallel processes."),
        viewpoint: str = typer.Option("default", help="Endoscope viewpoint: default, similar or extreme."),
        expert_mode: str = typer.Option("success", help="Scripted expert behaviour (success or a failure mode)."),
        camera_motion: str = typer.Option(
            "off", help="A smoothly moving endoscope: MM,DEG[,PERIOD_S] (e.g. 4,3: a sinusoidal 4 mm / 3 deg pan "
            "and translation, period 8 s); true poses in gt/camera_pose_world.npy. off: a still endoscope."),
        max_frames: int | None = typer.Option(None, help="Stop each episode after this many frames (a quick "
                                                 "preview); default: the whole expert script."),
        final_rest_s: float = typer.Option(0.0, help="Seconds of motionless rest recorded after the expert's "
                                           "script, so a generator sees the goal state with a whole horizon "
                                           "of no motion (docs/sim.md)."),
    ) -> None:
        """Record scripted-expert stereo demonstrations with ground truth in gt/, with a progress bar per episode."""
        from flowkit.cli.console import cli_console
        from rich.table import Table

        from flowkit.cli.progress import rich_record_progress
        from flowkit.sim.camera import CameraMotion
        from flowkit.sim.record import RecordConfig, record

        cfg = RecordConfig(task=task, robot=robot, episodes=episodes, out=out, seed=seed,
                           resolution=_resolution(resolution), format=format, workers=workers,
                           viewpoint=viewpoint, expert_mode=expert_mode,
                           camera_motion=CameraMotion.parse(camera_motion), max_frames=max_frames,
                           final_rest_s=final_rest_s)
        with rich_record_progress(cli_console()) as bars:
            results = record(cfg, progress=bars)
        table = Table(title=f"flowkit sim record: {task} on {robot}")
        for col in ("episode", "frames", "success", "reason", "seconds"):
            table.add_column(col)
        for r in results:
            table.add_row(r.path.name, str(r.num_frames), "[green]yes" if r.success else "[red]no", r.reason,
                          f"{r.wall_s:.1f}")
        cli_console().print(table)
        ok = sum(r.success for r in results)
        cli_console().print(f"{ok}/{len(results)} successful demonstrations in {out} (failures are kept with their outcome)")

    @sim.command("dataset")
    @friendly
    def dataset_cmd(
        videos: Path = typer.Argument(..., help="Output folder of flowkit sim record (one sub-folder per episode)."),
        out: Path = typer.Option(..., "--out", "-o", help="LeRobot dataset folder to write (resumes when it exists)."),
        num_queries: int = typer.Option(64, help="K, queries per episode (the extraction default)."),
        num_points: int = typer.Option(1024, help="N, object cloud points per frame."),
        horizon: int = typer.Option(16, help="H, future steps of the contact-flow targets."),
        include_actions: Optional[bool] = typer.Option(
            None, "--include-actions/--no-include-actions",
            help="Write gt/ kinematics as observation.state / action (default: when the recordings have them)."),
    ) -> None:
        """Write the contact-flow dataset of recordings from their ground truth (gt/), beside an extracted one."""
        from flowkit.cli.console import cli_console

        from flowkit.dataset.config import DatasetWriterConfig
        from flowkit.sim.truth_dataset import TruthDatasetConfig, write_truth_dataset

        cfg = TruthDatasetConfig(num_queries=num_queries, num_points=num_points, horizon=horizon,
                                 writer=DatasetWriterConfig(include_actions=include_actions))
        result = write_truth_dataset(videos, out, cfg)
        cli_console().print(
            f"true-label dataset {result.root}: {len(result.written)} episode(s) written, {len(result.skipped)} "
            f"already there, {result.num_episodes} in all (check it with: flowkit validate {result.root})"
        )

    @sim.command("view")
    @friendly
    def view_cmd(
        task: str = typer.Option(..., help="Task scene to show."),
        robot: str = typer.Option("dvrk", help="dvrk or lapsurgie."),
        seed: int = typer.Option(0, help="Scene seed."),
        viewpoint: str = typer.Option("default", help="default, similar or extreme."),
        save: Optional[Path] = typer.Option(None, "--save", help="Write an .rrd instead of spawning a viewer."),
    ) -> None:
        """Show a task scene (frame 0: stereo images, depth, masks, prompts) in rerun."""
        from flowkit.cli.console import cli_console

        from flowkit.viz.sim import view_scene

        rrd = view_scene(task, robot, seed=seed, viewpoint=viewpoint, save=save)
        if rrd is not None:
            cli_console().print(f"rerun recording: {rrd}  (open with: rerun {rrd})")
