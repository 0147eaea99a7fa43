"""``flowkit deploy``: a batch of seeded closed-loop rollouts, resumable, with a JSON-lines log and a report.

``OUT/rollouts.jsonl`` holds one :meth:`RolloutResult.record` per finished rollout; a rerun of the same command
skips the seeds already there (a changed configuration is refused: ``OUT/deploy.json`` records it).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from flowkit.deploy.config import DeployConfig
from flowkit.errors import InputError

LOG_FILE = "rollouts.jsonl"
CONFIG_FILE = "deploy.json"


@dataclass(frozen=True)
class DeploySummary:
    """Success counts of a batch with a Wilson 95 % interval."""

    successes: int
    trials: int
    ci_low: float
    ci_high: float
    reasons: dict

    @property
    def rate(self) -> float:
        """successes / trials."""
        return self.successes / self.trials if self.trials else float("nan")


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy.stats.binomtest(...).proportion_ci)."""
    from scipy.stats import binomtest

    if trials == 0:
        return float("nan"), float("nan")
    ci = binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def summarize(records: list[dict]) -> DeploySummary:
    """Successes, trials, Wilson 95 % interval and failure-reason counts of rollout records."""
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson_interval(k, len(records))
    reasons: dict[str, int] = {}
    for r in records:
        if not r["success"]:
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return DeploySummary(successes=k, trials=len(records), ci_low=lo, ci_high=hi, reasons=reasons)


def _config_record(cfg: DeployConfig) -> dict:
    d = asdict(cfg)
    for k in ("episodes", "workers", "save", "progress", "out"):
        d.pop(k, None)
    return json.loads(json.dumps(d, default=str))


#: Policies driven by a generator checkpoint of ``flowkit train`` (``object_flow``: a generator trained without
#: contact, flowkit/eval/object_flow.py), all checked the same way.
GENERATOR_POLICIES = ("model", "object_flow")


def check_checkpoint(cfg: DeployConfig) -> None:
    """Refuse a checkpoint that cannot drive ``cfg.task``: not a checkpoint (a dataset, an empty folder), or K, H
    or N that disagree with the task's perception and controller. Raises :class:`InputError` naming the fix.
    A generator policy's (:data:`GENERATOR_POLICIES`) is checked here; a ``dp3`` checkpoint by
    :func:`flowkit.deploy.dp3_policy.check_dp3_checkpoint` (task, arms, N), a ``surgflow_idm`` one by
    :func:`flowkit.deploy.idm_policy.check_idm_checkpoint`."""
    if cfg.policy == "dp3":
        from flowkit.deploy.dp3_policy import check_dp3_checkpoint

        check_dp3_checkpoint(cfg)
        return
    if cfg.policy == "surgflow_idm":  # the IDM run and the generator it records (flowkit.deploy.idm_policy)
        from flowkit.deploy.idm_policy import check_idm_checkpoint

        check_idm_checkpoint(cfg)
        return
    if cfg.policy not in GENERATOR_POLICIES:
        return
    if cfg.checkpoint is None:
        raise InputError(f"--policy {cfg.policy} needs --checkpoint runs/NAME (a run folder written by `flowkit train`)")
    path = Path(cfg.checkpoint)
    if not path.exists():
        raise InputError(f"{path}: no such checkpoint; pass a run folder of `flowkit train` (runs/NAME)")
    if (path / "meta" / "info.json").is_file():
        raise InputError(f"{path}: this is a dataset, not a checkpoint; train on it with `flowkit train {path}` and "
                         "pass the run folder (runs/NAME) as --checkpoint")
    import yaml

    from flowkit.model.checkpoint import read_model_config, resolve_checkpoint

    ckpt = resolve_checkpoint(path)
    mcfg = read_model_config(ckpt)
    if mcfg.horizon < cfg.controller.replan_steps:
        raise InputError(f"{ckpt}: horizon H = {mcfg.horizon} is shorter than the controller's replan_steps = "
                         f"{cfg.controller.replan_steps}; lower --controller replan_steps or train with a longer horizon")
    try:
        full = yaml.safe_load((ckpt / "config.yaml").read_text()) or {}
    except Exception:  # noqa: BLE001  (the model section was read above; the rest is optional)
        full = {}
    ds = Path(str(full.get("dataset", ""))) if isinstance(full, dict) and full.get("dataset") else None
    if ds is None or not (ds / "meta" / "info.json").is_file():
        return
    info = json.loads((ds / "meta" / "info.json").read_text())
    feats = info.get("features", {})
    k = (feats.get("observation.queries", {}).get("shape") or [None])[0]
    n = (feats.get("observation.pointcloud", {}).get("shape") or [None])[0]
    want_k, want_n = expected_sizes(cfg)
    for name, got, want in (("K (queries)", k, want_k), ("N (cloud points)", n, want_n)):
        if got is not None and want is not None and int(got) != int(want):
            raise InputError(f"{ckpt}: trained on {ds} with {name} = {got}, but deploy perceives {want}; "
                             f"deploy with the pipeline the dataset was extracted with (--set ...), or retrain")
    tasks_file = ds / "meta" / "tasks.parquet"
    if tasks_file.is_file():
        import pandas as pd

        from flowkit.sim.tasks.base import get_task

        tasks = pd.read_parquet(tasks_file)
        texts = {str(t) for t in tasks.index} | {str(v) for v in tasks.reset_index().iloc[:, 0]}
        if texts and get_task(cfg.task).description not in texts:
            raise InputError(f"{ckpt}: trained on {ds}, whose tasks are {sorted(texts)}, not {cfg.task!r} "
                             f"({get_task(cfg.task).description!r}); pass a checkpoint trained on {cfg.task}")


def expected_sizes(cfg: DeployConfig) -> tuple[int | None, int | None]:
    """(K, N) the deploy perception produces."""
    if cfg.perception == "true":
        return cfg.num_queries, cfg.num_points
    from flowkit.deploy.rollout import pipeline_sizes

    return pipeline_sizes(cfg.pipeline, cfg.pipeline_overrides)


def _read_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a kill: that rollout runs again
            continue
    return out


def _one(cfg: DeployConfig, seed: int, keep_steps: bool):
    from flowkit.deploy.rollout import run_rollout

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_rollout(cfg, seed, keep_steps=keep_steps)


def deploy(cfg: DeployConfig, *, on_result=None) -> list[dict]:
    """Run (or resume) ``cfg.episodes`` rollouts; returns every record of the batch, in seed order.

    ``on_result(result, done, total)`` is called after each finished rollout (progress display)."""
    from flowkit.sim.tasks.base import get_task

    get_task(cfg.task)
    check_checkpoint(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = _config_record(cfg)
    cfg_file = out / CONFIG_FILE
    if cfg_file.is_file():
        old = json.loads(cfg_file.read_text())
        if old != rec:
            diff = sorted(k for k in set(old) | set(rec) if old.get(k) != rec.get(k))
            raise InputError(f"{cfg_file}: {out} holds rollouts of another configuration (differs in {diff}); "
                             "use another --out or delete the folder")
    else:
        cfg_file.write_text(json.dumps(rec, indent=2, sort_keys=True) + "\n")
    log = out / LOG_FILE
    done = {int(r["seed"]): r for r in _read_log(log)}
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    todo = [s for s in seeds if s not in done]
    keep = cfg.save is not None
    results = []

    def finish(res) -> None:
        line = json.dumps(res.record(), default=_json_default)
        with log.open("a", encoding="utf-8") as f:
            f.write(line + "\n")
        done[res.seed] = json.loads(line)
        results.append(res)
        if on_result is not None:
            on_result(res, len([s for s in seeds if s in done]), len(seeds))

    if cfg.workers <= 1 or len(todo) <= 1:
        for s in todo:
            finish(_one(cfg, s, keep))
    else:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(todo))) as ex:
            futs = [ex.submit(_one, cfg, s, keep) for s in todo]
            for f in as_completed(futs):
                finish(f.result())
    if keep and results:
        from flowkit.viz.deploy import save_rollouts

        save_rollouts(sorted(results, key=lambda r: r.seed), Path(cfg.save))
    return [done[s] for s in seeds]


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__dataclass_fields__"):
        return asdict(o)
    return str(o)
