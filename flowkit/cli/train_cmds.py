"""``flowkit train``: train the contact-flow generator on a flowkit LeRobot dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer, friendly) -> None:
    """Add the ``train`` command to the CLI."""

    @app.command()
    @friendly
    def train(
        dataset: Path = typer.Argument(..., help="A dataset written by flowkit extract."),
        out: Optional[Path] = typer.Option(None, "--out", help="Run folder [default: runs/<name>]."),
        config: str = typer.Option("cpu_small", "--config", help="Preset in pipelines/train/ or a YAML path."),
        device: str = typer.Option("auto", help="cpu, cuda or auto."),
        steps: Optional[int] = typer.Option(None, help="Training steps (overrides the preset)."),
        seed: Optional[int] = typer.Option(None, help="Random seed (overrides the preset)."),
        resume: bool = typer.Option(False, help="Continue from the run folder's latest checkpoint."),
        overwrite: bool = typer.Option(False, help="Start over in an existing run folder."),
        rerun: bool = typer.Option(False, "--rerun", help="Log training scalars to rerun."),
    ) -> None:
        """Train the flow-matching contact-flow generator (PointNet++ encoder, DiT velocity field)."""
        from rich.console import Console

        from flowkit.train.config import load_preset
        from flowkit.train.trainer import train as run_train

        overrides: dict = {"dataset": str(dataset), "device": device, "resume": resume, "overwrite": overwrite,
                           "rerun": rerun}
        if out is not None:
            overrides["output_dir"] = str(Path(out).parent)
            overrides["name"] = Path(out).name
        if steps is not None:
            overrides["steps"] = steps
        if seed is not None:
            overrides["seed"] = seed
        cfg = load_preset(config, **overrides)
        result = run_train(cfg)
        c = Console()
        c.print(f"run: {result.run_dir}  step {result.step}  final loss {result.final_loss:.4f}")
        for k, v in result.val_metrics.items():
            c.print(f"  val {k}: {v:.4g}")
        c.print(f"checkpoint: {result.checkpoint}")
