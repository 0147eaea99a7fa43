"""``flowkit eval``: the paper's comparisons (Tables I-III) in simulation, one report folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flowkit.errors import ConfigError


def _names(items: list[str] | None) -> tuple[str, ...]:
    """Repeatable and comma-separated values: ``--tasks a,b --tasks c`` -> (a, b, c)."""
    return tuple(x.strip() for it in items or () for x in it.split(",") if x.strip())


def build_config(*, suite, robot, tasks, methods, trials, seed, viewpoints, checkpoint, methods_file, out,
                 perception, resolution, max_duration, controller, decision_seeds, workers, save_rollouts=0,
                 decision_lead_frames: int = 16) -> object:
    """The :class:`EvalSuiteConfig` of the command's options (raises ConfigError naming the bad option)."""
    from flowkit.cli.deploy_cmds import build_config as deploy_config
    from flowkit.eval.config import EvalSuiteConfig, read_methods_file

    ckpts: dict[str, Path] = dict(read_methods_file(methods_file)) if methods_file is not None else {}
    for item in checkpoint or ():
        if "=" not in item:
            raise ConfigError(f"--checkpoint {item!r}: give NAME=PATH, e.g. --checkpoint surgflow=runs/sf")
        k, v = item.split("=", 1)
        ckpts[k.strip()] = Path(v.strip())
    # Robot, controller and resolution parsing are deploy's (one parser, same messages).
    d = deploy_config(robot=robot, task="needle_pickup", checkpoint=None, policy="oracle", episodes=1, seed=seed,
                      viewpoint="default", robot_option=[], controller=controller or [], out=out, save=None, workers=workers,
                      perception=perception, resolution=resolution, max_duration=max_duration, set_=[])
    return EvalSuiteConfig(out=out, suite=suite, robot=robot, tasks=_names(tasks), methods=_names(methods),
                           viewpoints=_names(viewpoints), checkpoints=tuple(sorted(ckpts.items())), trials=trials,
                           decision_seeds=decision_seeds, decision_lead_frames=decision_lead_frames, seed=seed,
                           perception=perception, resolution=d.resolution, max_duration_s=max_duration,
                           controller=d.controller, workers=workers, save_rollouts=save_rollouts)


def register(app: typer.Typer, friendly) -> None:
    """Add ``flowkit eval`` to the CLI."""
    from flowkit.deploy.config import EVAL_SEED

    @app.command("eval")
    @friendly
    def eval_cmd(
        out: Annotated[Path, typer.Option("--out", "-o", help="Report folder, e.g. reports/NAME.")],
        suite: Annotated[str, typer.Option(help="Named suite (paper: Tables I-II on dvrk, III on lapsurgie).")] = "paper",
        robot: Annotated[str, typer.Option(help="dvrk or lapsurgie.")] = "dvrk",
        tasks: Annotated[list[str] | None, typer.Option("--tasks", help="Tasks (repeatable or comma-separated; default: the suite's).")] = None,
        methods: Annotated[list[str] | None, typer.Option("--methods", help="Methods (repeatable or comma-separated; default: the suite's).")] = None,
        trials: Annotated[int, typer.Option(help="Closed-loop trials per method x task x viewpoint.")] = 30,
        seed: Annotated[int, typer.Option(help="First evaluation seed (must not overlap training seeds).")] = EVAL_SEED,
        viewpoints: Annotated[list[str] | None, typer.Option("--viewpoints", help="Viewpoints (repeatable or comma-separated).")] = None,
        checkpoint: Annotated[list[str] | None, typer.Option("--checkpoint", help="NAME=PATH of a checkpoint a method needs, "
            "e.g. surgflow=runs/sf (repeatable).")] = None,
        methods_file: Annotated[Path | None, typer.Option("--methods-file", help="YAML/JSON {checkpoints: {NAME: PATH}}.")] = None,
        decision_seeds: Annotated[int, typer.Option("--decision-seeds", help="Seeds per task whose demonstrations give "
            "the decision states of grasp-point accuracy (0: none).")] = 10,
        decision_lead_frames: Annotated[int, typer.Option("--decision-lead-frames", help="A decision state is this many "
            "frames before the grasp onset (default 16 = H: the earliest state whose horizon holds the grasp; 0: the onset, "
            "where the grasping jaw already sits on the grasp point).")] = 16,
        perception: Annotated[str, typer.Option(help="online (the extraction's stages) or true (simulator points).")] = "online",
        resolution: Annotated[str, typer.Option(help="Endoscope resolution per eye, WIDTHxHEIGHT.")] = "320x240",
        max_duration: Annotated[float | None, typer.Option(help="Rollout time limit, simulated seconds.")] = None,
        controller: Annotated[list[str] | None, typer.Option("--controller", help="Controller override K=V (repeatable).")] = None,
        workers: Annotated[int, typer.Option(help="Rollouts in parallel processes.")] = 1,
        save_rollouts: Annotated[int, typer.Option("--save-rollouts", help="Record the first N trials of each "
            "method x task x viewpoint to OUT/rollouts/METHOD-TASK-VIEWPOINT.rrd (rerun; 0: none).")] = 0,
    ) -> None:
        """Compare methods as the paper does: task success (Wilson intervals), grasp-point accuracy at decision
        states (paired Wilcoxon, Holm), LapSurgie transfer; writes report.md, PNGs and trials.jsonl (resumable)."""
        from flowkit.cli.console import cli_console
        from flowkit.eval import evaluate

        cfg = build_config(suite=suite, robot=robot, tasks=tasks, methods=methods, trials=trials, seed=seed,
                           viewpoints=viewpoints, checkpoint=checkpoint, methods_file=methods_file, out=out,
                           perception=perception, resolution=resolution, max_duration=max_duration,
                           controller=controller, decision_seeds=decision_seeds, workers=workers,
                           save_rollouts=save_rollouts, decision_lead_frames=decision_lead_frames)
        con = cli_console()
        result, path = evaluate(cfg, log=lambda s: con.print(s, highlight=False, markup=False))
        for m, why in result.not_run.items():
            con.print(f"{m}: {why}", highlight=False, markup=False)
        con.print(f"report: {path}", highlight=False, markup=False)
