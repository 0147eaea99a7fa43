"""``flowkit validate`` (check a dataset against its schema, load it with LeRobot) and ``flowkit dataset merge``."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer, friendly) -> None:
    """Add the dataset commands to the CLI."""

    @app.command()
    @friendly
    def validate(
        path: Path = typer.Argument(..., help="A dataset written by flowkit extract (--out folder)."),
        no_decode: bool = typer.Option(False, "--no-decode", help="Skip decoding the videos."),
    ) -> None:
        """Check a dataset against schemas/dataset.schema.json and load it with LeRobotDataset."""
        from flowkit.cli.console import cli_console

        from flowkit.dataset.validate import validate as run_validate

        report = run_validate(path, decode_videos=not no_decode)
        cli_console().print(report.render(), highlight=False)
        if not report.ok:
            raise typer.Exit(1)

    dataset = typer.Typer(no_args_is_help=True, help="Operations on flowkit datasets (merge).")
    app.add_typer(dataset, name="dataset")

    @dataset.command("merge")
    @friendly
    def merge(
        inputs: list[Path] = typer.Argument(..., help="Two or more flowkit datasets, in merged episode order."),
        out: Path = typer.Option(..., "--out", "-o", help="A new folder for the merged dataset."),
        repo_id: str = typer.Option("", "--repo-id", help="LeRobot repo id (default: local/<out folder name>)."),
        file_size_mb: float = typer.Option(
            1.0, "--file-size-mb", help="Start a new data/video file from this size (0: LeRobot's defaults, "
            "100/200 MB; appending to large files is slow)."),
    ) -> None:
        """Merge per-task datasets into one multi-task dataset (LeRobot's aggregate_datasets + meta/flowkit)."""
        from flowkit.cli.console import cli_console
        from flowkit.dataset.merge import MergeConfig, merge_datasets

        result = merge_datasets(MergeConfig(inputs=tuple(str(p) for p in inputs), out=str(out), repo_id=repo_id,
                                             file_size_mb=file_size_mb or None))
        console = cli_console()
        for part in result.inputs:
            console.print(f"{part.root}: episodes {part.first_episode}..{part.first_episode + part.num_episodes - 1}"
                          f" ({part.num_frames} frames, tasks {list(part.tasks)})", highlight=False)
        console.print(f"{result.root}: {result.num_episodes} episodes, {result.num_frames} frames, "
                      f"{len(result.tasks)} task(s) in {result.seconds:.1f} s", highlight=False)
