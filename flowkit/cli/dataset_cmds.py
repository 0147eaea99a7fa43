"""``flowkit validate``: check a contact-flow dataset against its schema and load it with LeRobot."""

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
