"""``flowkit deploy``: closed-loop rollouts of a policy on a simulated dVRK or LapSurgie."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flowkit.errors import ConfigError


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise ConfigError(f"{what} {it!r}: give KEY=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _number(text: str, what: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    raise ConfigError(f"{what}: {text!r} is not a number")


def build_config(*, robot, task, checkpoint, policy, episodes, seed, viewpoint, robot_option, controller, out, save,
                 workers, perception, resolution, max_duration, set_, model_samples: int = 1,
                 model_noise_scale: float = 1.0, pipeline: str = "default", num_points: int | None = None,
                 num_queries: int | None = None) -> object:
    """The :class:`DeployConfig` of the command's options (raises ConfigError naming the bad option)."""
    from dataclasses import fields

    from flowkit.control.config import ControllerConfig
    from flowkit.deploy.config import DeployConfig
    from flowkit.deploy.policy import available_policies
    from flowkit.robots.registry import available_robots, get_robot

    if robot not in available_robots():
        raise ConfigError(f"--robot {robot!r}: unknown robot; choose one of {available_robots()}")
    if policy not in available_policies():
        raise ConfigError(f"--policy {policy!r}: unknown policy; choose one of {available_policies()}")
    ropts = {k: _number(v, f"--robot-option {k}") for k, v in _pairs(robot_option, "--robot-option").items()}
    if ropts:
        try:
            get_robot(robot, **ropts)
        except TypeError as exc:
            raise ConfigError(f"--robot-option: {exc}") from None
    known = {f.name for f in fields(ControllerConfig)}
    cvals = {}
    for k, v in _pairs(controller, "--controller").items():
        if k not in known:
            import difflib

            near = difflib.get_close_matches(k, sorted(known), n=1)
            raise ConfigError(f"--controller {k}: unknown field" + (f"; did you mean {near[0]!r}?" if near else
                                                                    f"; fields: {sorted(known)}"))
        cvals[k] = _number(v, f"--controller {k}")
    ccfg = ControllerConfig(**cvals)  # not replace(): a default tau_off resolved from the default tau_on must follow
    if pipeline != "default" and perception != "online":
        raise ConfigError(f"--pipeline {pipeline!r} is the online perception's pipeline; it needs --perception online "
                          f"(got --perception {perception})")
    if perception == "online":
        from flowkit.etl.online import online_plan
        from flowkit.etl.pipeline import load_pipeline

        # an unknown name, a bad file, a bad --set or a stage that cannot run live fails here, before a rollout
        online_plan(load_pipeline(pipeline, tuple(set_)))
    try:
        w, h = (int(x) for x in resolution.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--resolution {resolution!r}: give WIDTHxHEIGHT, e.g. 320x240") from None
    if num_points is not None and perception != "true":
        raise ConfigError(f"--num-points {num_points} sizes the true perception's cloud; online perception takes the "
                          "pipeline's (--set pointclouds.num_points=N)")
    if num_queries is not None and perception != "true":
        raise ConfigError(f"--num-queries {num_queries} sizes the true perception's queries; online perception takes "
                          "the pipeline's (--set queries.num_queries=K)")
    sizes = {} if num_points is None else {"num_points": int(num_points)}
    if num_queries is not None:
        sizes["num_queries"] = int(num_queries)
    return DeployConfig(task=task, robot=robot, policy=policy, checkpoint=checkpoint, episodes=episodes, seed=seed,
                        viewpoint=viewpoint, robot_options=tuple(sorted(ropts.items())), out=out, save=save,
                        workers=workers, perception=perception, resolution=(w, h), controller=ccfg,
                        max_duration_s=max_duration, pipeline=pipeline, pipeline_overrides=tuple(set_),
                        model_samples=model_samples, model_noise_scale=model_noise_scale, **sizes)


def register(app: typer.Typer, friendly) -> None:
    """Add ``flowkit deploy`` to the CLI."""
    from flowkit.deploy.config import EVAL_SEED

    @app.command("deploy")
    @friendly
    def deploy_cmd(
        robot: str = typer.Option("dvrk", help="dvrk or lapsurgie."),
        task: str = typer.Option(..., help="single_reveal, bimanual_reveal, needle_pickup or needle_handover."),
        checkpoint: Optional[Path] = typer.Option(None, help="Run folder of `flowkit train` (--policy model, object_flow, dp3, surgflow_idm or tool_flow)."),
        policy: str = typer.Option("model", help="model (the trained generator), oracle (true future contact flow), dp3 (the DP3 baseline), surgflow_idm (SurgFlow+IDM), tool_flow (the Tool Flow baseline) or object_flow."),
        episodes: int = typer.Option(10, help="Rollouts, seeds seed, seed+1, ..."),
        seed: int = typer.Option(EVAL_SEED, help="First seed (default: disjoint from recording seeds)."),
        viewpoint: str = typer.Option("default", help="Endoscope viewpoint: default, similar or extreme."),
        robot_option: list[str] = typer.Option([], "--robot-option", help="Robot config override K=V (repeatable)."),
        controller: list[str] = typer.Option([], "--controller", help="Controller config override K=V, e.g. tau_on=0.4."),
        out: Path = typer.Option(Path("deploy-out"), "--out", "-o", help="Folder for rollouts.jsonl and the report."),
        save: Optional[Path] = typer.Option(None, help="Write a rerun recording of the rollouts (.rrd)."),
        workers: int = typer.Option(1, help="Rollouts in parallel processes."),
        perception: str = typer.Option("online", help="online (the extraction's stages on the video) or true (simulator points)."),
        resolution: str = typer.Option("320x240", help="Endoscope resolution per eye, WIDTHxHEIGHT."),
        max_duration: Optional[float] = typer.Option(None, help="Rollout time limit, simulated seconds (default per task)."),
        pipeline: str = typer.Option("default", help="Online perception pipeline: a name in pipelines/ (e.g. moving_camera) or a YAML file."),
        set_: list[str] = typer.Option([], "--set", help="Perception pipeline override, e.g. --set disparity.num_disparities=96."),
        model_samples: int = typer.Option(1, "--model-samples", help="Generator samples per replanning, averaged (--policy model)."),
        model_noise_scale: float = typer.Option(1.0, "--model-noise-scale", help="Sampling temperature of the generator's starting noise (--policy model): 1 samples, 0 gives one deterministic prediction."),
        num_points: Optional[int] = typer.Option(None, "--num-points", help="N cloud points of --perception true (default 1024; a checkpoint's dataset N)."),
        num_queries: Optional[int] = typer.Option(None, "--num-queries", help="K queries of --perception true (default 64; a checkpoint's dataset K)."),
    ) -> None:
        """Run a policy closed-loop in simulation and report task success (Wilson 95 % intervals)."""
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
        from rich.table import Table
        from rich.text import Text

        from flowkit.cli.console import cli_console
        from flowkit.deploy.run import LOG_FILE, deploy, summarize

        cfg = build_config(robot=robot, task=task, checkpoint=checkpoint, policy=policy, episodes=episodes, seed=seed,
                           viewpoint=viewpoint, robot_option=robot_option, controller=controller, out=out, save=save,
                           workers=workers, perception=perception, resolution=resolution, max_duration=max_duration,
                           set_=set_, model_samples=model_samples, model_noise_scale=model_noise_scale,
                           pipeline=pipeline, num_points=num_points,
                           num_queries=num_queries)
        con = cli_console()
        with Progress(TextColumn("[bold]deploy"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
                      TimeElapsedColumn(), console=con, transient=False) as prog:
            bar = prog.add_task("", total=episodes)

            def on_result(res, done, total):
                from rich.markup import escape

                mark = "[green]ok[/]" if res.success else f"[red]{escape(res.reason)}[/]"
                prog.update(bar, completed=done, description=f"seed {res.seed}: {mark}")

            records = deploy(cfg, on_result=on_result)
            prog.update(bar, completed=len(records))
        table = Table(title=f"flowkit deploy: {policy} on {task} / {robot} ({viewpoint} view, {perception} perception)")
        for col in ("seed", "outcome", "reason", "detail", "frames", "replans", "predict ms", "wall s"):
            table.add_column(col)
        for r in records:
            table.add_row(str(r["seed"]), "[green]success" if r["success"] else "[red]failure", Text(r["reason"]),
                          Text(str(r["detail"])[:80]), str(r["num_frames"]), str(r["replans"]),
                          f"{r['latency_ms'].get('predict', float('nan')):.1f}", f"{r['wall_s']:.1f}")
        con.print(table)
        s = summarize(records)
        why = ", ".join(f"{k}: {v}" for k, v in sorted(s.reasons.items())) or "none"
        con.print(f"success {s.successes}/{s.trials} = {100 * s.rate:.0f} % (Wilson 95 % CI "
                  f"{100 * s.ci_low:.0f}-{100 * s.ci_high:.0f} %); failures: {why}; log: {out / LOG_FILE}")
        if save is not None:
            con.print(f"rerun recording: {save} (open with `rerun {save}`)")
