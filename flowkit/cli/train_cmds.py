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
        out: Optional[Path] = typer.Option(None, "--out", help="Run folder (default: runs/<name>)."),
        config: str = typer.Option("cpu_small", "--config", help="Preset in pipelines/train/ or a YAML path."),
        device: str = typer.Option("auto", help="cpu, cuda or auto."),
        steps: Optional[int] = typer.Option(None, help="Training steps (overrides the preset)."),
        seed: Optional[int] = typer.Option(None, help="Random seed (overrides the preset)."),
        resume: bool = typer.Option(False, help="Continue from the run folder's latest checkpoint."),
        overwrite: bool = typer.Option(False, help="Start over in an existing run folder."),
        rerun: bool = typer.Option(False, "--rerun", help="Log training scalars to rerun."),
        eval_only: bool = typer.Option(False, "--eval-only", help="Evaluate --checkpoint on the held-out "
                                       "episodes instead of training (--out: the JSON report)."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="With --eval-only: a run folder "
                                                  "runs/NAME or a step folder."),
        recordings: Optional[Path] = typer.Option(None, "--recordings", help="With --eval-only: the simulator "
                                                  "recordings (with gt/) the episodes came from, for the "
                                                  "grasp-point error."),
        val_samples: int = typer.Option(500, "--val-samples", help="With --eval-only: validation frames per task."),
        k: int = typer.Option(5, "--k", help="With --eval-only: samples per frame (minADE@k)."),
        generator: Optional[Path] = typer.Option(None, "--generator", help="With an idm preset (family: idm): "
                                                 "the SurgFlow generator run the IDM pairs with at deploy."),
    ) -> None:
        """Train the flow-matching contact-flow generator (PointNet++ encoder, DiT velocity field).

        With --eval-only, evaluate a checkpoint on the run's held-out episodes instead: flow errors by
        query state against zero-motion and constant-velocity baselines, contact F1, and the grasp-point
        error at decision states against Random and Max Flow.
        """
        from flowkit.cli.console import cli_console

        if eval_only:
            _eval_only(dataset, checkpoint, recordings, val_samples, k, out, device, seed)
            return

        from flowkit.train.baselines import BASELINE_TRAINERS, preset_family

        family = preset_family(config)
        if family in BASELINE_TRAINERS:  # `family: dp3` / `family: idm` in the YAML: a baseline (flowkit.train.*)
            _train_baseline(family, dataset, config, generator=generator, out=out, device=device, steps=steps,
                            seed=seed, overwrite=overwrite)
            return
        if generator is not None:
            from flowkit.errors import ConfigError

            raise ConfigError(f"--generator {generator}: only an IDM preset (family: idm, e.g. --config idm_cpu) "
                              f"pairs with a generator; {config!r} is not one")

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


def _train_baseline(family: str, dataset: Path, config: str, *, generator: Path | None, out: Path | None,
                    device: str, steps: int | None, seed: int | None, overwrite: bool) -> None:
    """Train baseline ``family`` (DP3, or the IDM, the one that takes ``--generator``) and print a summary."""
    from flowkit.cli.console import cli_console
    from flowkit.train.baselines import baseline_trainer

    load_preset, train = baseline_trainer(family)
    overrides: dict = {"dataset": str(dataset), "device": device, "overwrite": overwrite}
    if generator is not None and family == "idm":  # DP3 pairs with no generator (--generator is ignored there)
        overrides["generator"] = str(generator)
    if out is not None:
        overrides.update(output_dir=str(Path(out).parent), name=Path(out).name)
    overrides.update({k: v for k, v in (("steps", steps), ("seed", seed)) if v is not None})
    res = train(load_preset(config, **overrides))
    n = max(1, len(res.losses) // 10)
    cli_console().print(f"{family} run: {res.run_dir}  {len(res.losses)} steps, loss {sum(res.losses[:n]) / n:.4f} "
                        f"-> {sum(res.losses[-n:]) / n:.4f}, {res.samples_per_s:.0f} samples/s; checkpoint: "
                        f"{res.checkpoint}")


def _eval_only(dataset: Path, checkpoint: Path | None, recordings: Path | None, val_samples: int, k: int,
               out: Path | None, device: str, seed: int | None) -> None:
    import json

    from flowkit.cli.console import cli_console
    from flowkit.errors import ConfigError
    from flowkit.train.evaluation import EvalConfig, evaluate_checkpoint

    if checkpoint is None:
        raise ConfigError("--eval-only needs --checkpoint runs/NAME (the run folder or a step folder)")
    cfg = EvalConfig(dataset=str(dataset), checkpoint=str(checkpoint), recordings=str(recordings or ""),
                     val_samples=val_samples, samples=k, device=device, seed=seed or 0)
    report = evaluate_checkpoint(cfg)
    c = cli_console()
    for table in evaluation_tables(report):
        c.print(table)
    if report.grasp is None:
        c.print(f"grasp-point error skipped: {report.grasp_skipped}")
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(report.to_json(), indent=2) + "\n")
        c.print(f"report: {out}")


def _fmt(x: float | None, spec: str = ".2f") -> str:
    import math

    return "-" if x is None or math.isnan(x) else format(x, spec)


def evaluation_tables(report) -> list:
    """Rich tables of an :class:`~flowkit.train.evaluation.EvalReport`: flow errors by query state, contact,
    and the grasp-point error with its paired comparisons."""
    from rich.table import Table

    from flowkit.train.metrics import GRASP_METHODS, QUERY_STATES

    f = report.flow
    rows = ", ".join(f"{t}: {n}" for t, n in report.rows_per_task.items())
    t1 = Table(title=f"flow error (mm) on held-out frames ({rows}), k = {report.samples} samples")
    for col in ("query state", "share", "mean of samples", f"minADE@{report.samples}", "averaged pred.",
                "zero motion", "const. velocity"):
        t1.add_column(col)
    for s in QUERY_STATES:
        t1.add_row(s.replace("_", " "), _fmt(f[f"{s}_share"], ".0%"), _fmt(f[f"{s}_mean_sample_ade_mm"]),
                   _fmt(f[f"{s}_min_ade_mm"]), _fmt(f[f"{s}_ade_mm"]), _fmt(f[f"{s}_zero_ade_mm"]),
                   _fmt(f[f"{s}_cv_ade_mm"]))
    t1.add_row("all", "100%", _fmt(f["mean_sample_ade_mm"]), _fmt(f["min_ade_mm"]), _fmt(f["ade_mm"]),
               _fmt(f["zero_ade_mm"]), _fmt(f["cv_ade_mm"]))
    t2 = Table(title="contact")
    for col in ("metric", "model", "contact everywhere"):
        t2.add_column(col)
    t2.add_row("contact F1", _fmt(f["contact_f1"], ".3f"), _fmt(f["all_contact_f1"], ".3f"))
    tables = [t1, t2]
    if report.grasp is not None:
        g = report.grasp
        tasks = list(g["n"])
        t3 = Table(title="grasp-point error at decision states (mm), median [IQR]")
        t3.add_column("method")
        for t in tasks:
            t3.add_column(f"{t} (n={g['n'][t]})")
        t3.add_column("Δ vs SurgFlow [95% CI] (all)")
        t3.add_column("p Holm (all)")
        for m in GRASP_METHODS:
            cells = [f"{_fmt(v[0], '.1f')} [{_fmt(v[1], '.1f')}-{_fmt(v[2], '.1f')}]"
                     for v in (g["median_iqr_mm"][m][t] for t in tasks)]
            comp = g["comparisons"]["all"].get(m)
            delta = "" if comp is None else (f"{_fmt(comp['delta_median_mm'], '.1f')} "
                                             f"[{_fmt(comp['ci_low_mm'], '.1f')}, {_fmt(comp['ci_high_mm'], '.1f')}]")
            p = "" if comp is None else _fmt(comp["p_holm"], ".2g")
            t3.add_row(m, *cells, delta, p)
        tables.append(t3)
    return tables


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
