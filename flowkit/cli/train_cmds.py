"""``flowkit train``: train the contact-flow generator on a flowkit LeRobot dataset."""

from __future__ import annotations

import os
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
        from flowkit.cli.console import cli_console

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
        try:
            with _without_trainer_resume_hint():
                result = run_train(cfg)
        except KeyboardInterrupt:
            hint = resume_hint(dataset=dataset, run_dir=cfg.run_dir, config=config, device=device, steps=steps,
                               seed=seed, rerun=rerun)
            cli_console(stderr=True).print(f"interrupted; resume with:\n  {hint}", highlight=False, markup=False)
            raise typer.Exit(130) from None
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun only rank 0 reports
            return
        c = cli_console()
        c.print(f"run: {result.run_dir}  step {result.step}  final loss {result.final_loss:.4f}")
        if result.val_metrics:
            c.print(validation_table(result.val_metrics))
        c.print(f"checkpoint: {result.checkpoint}  (metrics per evaluation: {result.run_dir / 'metrics.csv'})")
        if result.best is not None:
            c.print(f"best validation {result.best['metric']} {result.best['value']:.3f} at step {result.best['step']}: "
                    f"{result.run_dir / 'checkpoints' / 'best'}")


def resume_hint(*, dataset: Path, run_dir: Path, config: str, device: str = "auto", steps: int | None = None,
                seed: int | None = None, rerun: bool = False) -> str:
    """The ``flowkit train`` command that continues an interrupted run: the user's own options (only ones
    ``flowkit train`` has) plus ``--out RUN_DIR --resume``."""
    import shlex

    parts = ["flowkit", "train", str(dataset), "--out", str(run_dir)]
    if config != "cpu_small":
        parts += ["--config", config]
    if device != "auto":
        parts += ["--device", device]
    if steps is not None:
        parts += ["--steps", str(steps)]
    if seed is not None:
        parts += ["--seed", str(seed)]
    if rerun:
        parts.append("--rerun")
    parts.append("--resume")
    return " ".join(shlex.quote(p) for p in parts)


class _TrainerHintFilter:
    """Drops the trainer's own "interrupted; resume with: ..." log line, whose options (``--name``,
    ``--output-dir``) ``flowkit train`` does not have; the CLI prints :func:`resume_hint` instead."""

    def filter(self, record) -> bool:
        return not str(record.msg).startswith("interrupted; resume with")


class _without_trainer_resume_hint:
    def __enter__(self):
        import logging

        self._logger, self._filter = logging.getLogger("flowkit.train.trainer"), _TrainerHintFilter()
        self._logger.addFilter(self._filter)

    def __exit__(self, *exc) -> None:
        self._logger.removeFilter(self._filter)


# (model metric, the trivial baseline it must beat, what that baseline predicts); F1 higher is better,
# the rest lower.
_REPORT: tuple[tuple[str, str | None, str], ...] = (
    ("ade_mm", "zero_ade_mm", "zero motion"),
    ("fde_mm", "zero_fde_mm", "zero motion"),
    ("sample_ade_mm", "zero_ade_mm", "zero motion"),
    ("contact_f1", "all_contact_f1", "contact everywhere"),
    ("grasp_error_median_mm", "random_grasp_error_mm", "random query"),
    ("grasp_error_mm", None, ""),
    ("val_loss", None, ""),
)


def validation_table(metrics: dict[str, float]):
    """A rich table of the final validation: each metric next to the trivial baseline it must beat."""
    from rich.table import Table

    t = Table(title="validation (EMA weights)")
    for col in ("metric", "model", "baseline", "baseline predicts"):
        t.add_column(col)
    for name, base, what in _REPORT:
        if name not in metrics:
            continue
        b = metrics.get(base) if base else None
        t.add_row(name, f"{metrics[name]:.4g}", "" if b is None else f"{b:.4g}", what if b is not None else "")
    return t
