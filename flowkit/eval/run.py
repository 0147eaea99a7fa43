"""``run_suite(cfg) -> EvalResult``: every method of a suite on every task, the way the paper measures it.

- **Task success** (Tables I and III): each method with a policy runs ``cfg.trials`` seeded rollouts per task and
  viewpoint through :func:`flowkit.deploy.run.deploy`, one deploy folder per cell under ``OUT/rollouts/``, so a
  rerun skips finished trials (deploy's ``rollouts.jsonl``). Cells get Wilson 95 % intervals
  (:func:`flowkit.deploy.run.summarize`). ``needle_handover`` is scored, as in the paper, on the trials whose first
  arm picked the needle up (a ``grasped`` event in the rollout's log). With ``cfg.save_rollouts = N`` the first N
  trials of each cell run first with deploy's ``save``, recorded to ``OUT/rollouts/<method>/<task>_<viewpoint>/
  first_trials.rrd``, inside the cell's deploy folder (:func:`recording_path`); finished trials are never re-run to record them (the cell's ``recording_note`` says so).
- **Grasp-point accuracy** (Table II): the decision states of the first ``cfg.decision_seeds`` evaluation seeds per
  task (:mod:`flowkit.eval.grasp`), each grasp method's error at each (Tool Flow from its own generator on the
  tools' jaw midpoints at the same states), cached in ``OUT/grasp.jsonl`` (a rerun skips finished states),
  summarised by :func:`flowkit.train.metrics.grasp_point_summary` (median [IQR], paired one-sided Wilcoxon with
  Holm correction, bootstrap 95 % interval of the median improvement of SurgFlow).
- Methods whose checkpoint is missing are not run and say so; evaluation seeds that overlap a checkpoint's
  training seeds are refused (:mod:`flowkit.eval.seeds`).

``OUT/trials.jsonl`` is rewritten at the end with every trial and decision state; the report
(:func:`flowkit.eval.report.write_report`) reads only the returned :class:`EvalResult`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

import flowkit.eval.object_flow  # noqa: F401  (registers the object_flow policy)
from flowkit.deploy.config import DeployConfig
from flowkit.deploy.run import (
    LOG_FILE,
    DeploySummary,
    _json_default,
    _read_log,
    deploy,
    summarize,
)
from flowkit.errors import InputError
from flowkit.eval.config import EvalSuiteConfig
from flowkit.eval.methods import Method, MissingCheckpointError, get_method
from flowkit.eval.seeds import TrainingSeeds, check_disjoint, training_seeds

TRIALS_FILE = "trials.jsonl"
GRASP_LOG = "grasp.jsonl"
ROLLOUTS_DIR = "rollouts"
#: Tasks scored only on trials with a successful first pickup (the paper's Table I note).
PICKUP_SCORED_TASKS = frozenset({"needle_handover"})


@dataclass
class SuccessCell:
    """Task success of one method on one task and viewpoint."""

    method: str
    task: str
    viewpoint: str
    status: str
    """``run``, ``inapplicable`` (the paper's '---') or ``not run``."""
    reason: str = ""
    records: list[dict] = field(default_factory=list)
    summary: DeploySummary | None = None
    """Over the scored trials."""
    scored_on: str = "all trials"
    """Which trials count: 'all trials' or 'trials with a successful pickup'."""
    recording: Path | None = None
    """The rerun recording of the cell's first ``save_rollouts`` trials (:func:`recording_path`), if made."""
    recording_note: str = ""
    """Why the cell has no recording although one was asked for."""


@dataclass
class EvalResult:
    """Everything a suite measured (what the report is written from)."""

    config: EvalSuiteConfig
    methods: list[str]
    not_run: dict[str, str]
    """method -> why it was not run."""
    cells: list[SuccessCell]
    grasp_methods: list[str]
    grasp_states: list[dict]
    """One per decision state: task, seed, arm, frame, ``errors_mm`` {method: error} and, when the grasp log has
    them, :func:`flowkit.eval.grasp.state_points`'s ``queries_obj_mm``, ``truth_obj_mm``, ``points_obj_mm``, and
    ``tool_flow`` {method: :func:`flowkit.eval.grasp.tool_flow_selection`'s detail} for Tool Flow methods."""
    grasp_summary: dict | None
    """:func:`grasp_point_summary` of the paired errors (None without SurgFlow or without states)."""
    grasp_notes: list[str]
    training: list[dict]
    """:meth:`TrainingSeeds.record` of each checkpoint."""

    def cell(self, method: str, task: str, viewpoint: str) -> SuccessCell | None:
        """The cell of (method, task, viewpoint), or None."""
        for c in self.cells:
            if (c.method, c.task, c.viewpoint) == (method, task, viewpoint):
                return c
        return None


def picked_up(record: dict) -> bool:
    """Whether a rollout record shows a first grasp of the object (a ``grasped`` event)."""
    return any(e.get("kind") == "grasped" for e in record.get("events", []))


def scored_trials(task: str, records: list[dict]) -> tuple[list[dict], str]:
    """The trials of ``task`` that count for its success rate, and which they are: all of them, or for
    :data:`PICKUP_SCORED_TASKS` those with a successful pickup (:func:`picked_up`)."""
    if task in PICKUP_SCORED_TASKS:
        return [r for r in records if picked_up(r)], "trials with a successful pickup"
    return list(records), "all trials"


def _deploy_config(cfg: EvalSuiteConfig, *, task: str, policy: str, checkpoint: Path | None, viewpoint: str,
                   out: Path, samples: int) -> DeployConfig:
    return DeployConfig(task=task, robot=cfg.robot, policy=policy, checkpoint=checkpoint, episodes=cfg.trials,
                        seed=cfg.seed, viewpoint=viewpoint, out=out, workers=cfg.workers, resolution=cfg.resolution,
                        perception=cfg.perception, controller=cfg.controller, max_duration_s=cfg.max_duration_s,
                        model_samples=samples, progress=False)


def _resolve(cfg: EvalSuiteConfig) -> tuple[list[Method], dict[str, str], dict[str, Path]]:
    methods, not_run, paths = [], {}, {}
    ckpts = cfg.checkpoint_map
    for name, path in ckpts.items():
        if not Path(path).exists():
            raise InputError(f"--checkpoint {name}={path}: no such folder; pass a run folder of `flowkit train`")
    for name in cfg.method_list:
        m = get_method(name)
        try:
            p = m.checkpoint_path(ckpts)
        except MissingCheckpointError as exc:
            not_run[name] = str(exc)
            continue
        methods.append(m)
        if p is not None:
            paths[m.checkpoint] = p
    return methods, not_run, paths


def _check_seeds(cfg: EvalSuiteConfig, paths: dict[str, Path]) -> list[TrainingSeeds]:
    seeds = sorted(set(cfg.trial_seeds) | set(cfg.grasp_seeds))
    out = []
    for path in dict.fromkeys(Path(p).resolve() for p in paths.values()):  # one check per distinct checkpoint
        ts = training_seeds(path)
        for task in cfg.task_list:
            check_disjoint(task, seeds, ts)
        out.append(ts)
    return out


def cell_dir(cfg: EvalSuiteConfig, method: str, task: str, viewpoint: str) -> Path:
    """``OUT/rollouts/<method>/<task>_<viewpoint>``: a success cell's deploy folder (its ``rollouts.jsonl``)."""
    return Path(cfg.out) / ROLLOUTS_DIR / method / f"{task}_{viewpoint}"


def recording_path(cfg: EvalSuiteConfig, method: str, task: str, viewpoint: str) -> Path:
    """``<cell folder>/first_trials.rrd``: the rerun recording of a success cell's first trials, inside the cell's
    deploy folder, so deleting the folder (what deploy says to do when a cell's config changed) deletes it too."""
    return cell_dir(cfg, method, task, viewpoint) / "first_trials.rrd"


def _record_first_trials(cfg: EvalSuiteConfig, dcfg: DeployConfig, path: Path, on_result) -> tuple[Path | None, str]:
    """Record the cell's first ``cfg.save_rollouts`` trials: one deploy call of those seeds with ``save`` (same
    folder and log, so the cell's main call then skips them). An existing recording is kept; seeds that finished
    unrecorded (an earlier run without ``save_rollouts``, or one killed while recording) are not re-run: the
    returned note says so and how to get the recording."""
    import os

    if path.is_file() and path.stat().st_size > 0:
        return path, ""
    first = cfg.trial_seeds[: cfg.save_rollouts]
    finished = {int(r["seed"]) for r in _read_log(Path(dcfg.out) / LOG_FILE)}
    if finished & set(first):
        return None, (f"not recorded: seed(s) {sorted(finished & set(first))} had finished unrecorded and are not "
                      f"re-run (delete {dcfg.out} to re-run the cell with its recording)")
    tmp = path.with_name(path.name + ".tmp")
    deploy(replace(dcfg, episodes=len(first), save=tmp), on_result=on_result)
    os.replace(tmp, path)  # a recording cut by a kill is never taken for a finished one
    return path, ""


def _success(cfg: EvalSuiteConfig, methods: list[Method], paths: dict[str, Path], log: Callable[[str], None]
             ) -> list[SuccessCell]:
    cells = []
    for m in methods:
        if m.policy is None:
            continue
        ckpt = paths.get(m.checkpoint) if m.checkpoint else None
        for task in cfg.task_list:
            for vp in cfg.viewpoint_list:
                if not m.applies_to(task):
                    cells.append(SuccessCell(m.name, task, vp, "inapplicable", f"{m.label} is not defined on {task}"))
                    continue
                out = cell_dir(cfg, m.name, task, vp)
                dcfg = _deploy_config(cfg, task=task, policy=m.policy, checkpoint=ckpt, viewpoint=vp, out=out,
                                      samples=cfg.model_samples)
                log(f"task success: {m.name} on {task} ({vp} view), {cfg.trials} trials")

                def on_result(r, d, n, _m=m.name):
                    log(f"  {_m} seed {r.seed}: {'ok' if r.success else r.reason} ({d}/{n})")

                rrd, why = None, ""
                if cfg.save_rollouts:
                    rrd, why = _record_first_trials(cfg, dcfg, recording_path(cfg, m.name, task, vp), on_result)
                    if why:
                        log(f"  {m.name} on {task} ({vp} view): {why}")
                records = deploy(dcfg, on_result=on_result)
                scored, on = scored_trials(task, records)
                cells.append(SuccessCell(m.name, task, vp, "run", records=records, summary=summarize(scored),
                                         scored_on=on, recording=rrd, recording_note=why))
    return cells


def _grasp(cfg: EvalSuiteConfig, methods: list[Method], paths: dict[str, Path], log: Callable[[str], None]
           ) -> tuple[list[str], list[dict], list[str]]:
    from flowkit.deploy.policy import RolloutState, build_policy
    from flowkit.deploy.run import expected_sizes
    from flowkit.eval.grasp import (
        TOOL_FLOW_RULE,
        grasp_log_fields,
        method_grasp_selection,
        sim_decision_states,
        state_points,
        tool_flow_predictions,
    )

    gm = [m for m in methods if m.grasp_rule is not None]
    if not gm or cfg.decision_seeds == 0:
        return [], [], []
    logf = Path(cfg.out) / GRASP_LOG
    logf.parent.mkdir(parents=True, exist_ok=True)

    def key(task, seed, m: Method) -> str:
        ck = str(Path(paths[m.checkpoint]).resolve()) if m.checkpoint else ""
        # States at the onset itself (lead 0, the definition before decision_lead_frames) keep their old keys.
        lead = f"|lead{cfg.decision_lead_frames}" if cfg.decision_lead_frames else ""
        return f"{task}|{seed}|{m.name}|{m.grasp_rule}|{ck}|{cfg.top_k}|{cfg.grasp_samples}{lead}"

    done: dict[str, dict] = {}
    for r in _read_log(logf):
        done[r["key"]] = r
    states: list[dict] = []
    notes: list[str] = []
    for task in cfg.task_list:
        base = _deploy_config(cfg, task=task, policy="model", checkpoint=None, viewpoint="default",
                              out=Path(cfg.out), samples=cfg.grasp_samples)
        k, n = expected_sizes(base)
        base = replace(base, num_queries=k or base.num_queries, num_points=n or base.num_points)
        for seed in cfg.grasp_seeds:
            todo = [m for m in gm if key(task, seed, m) not in done]
            if todo:
                log(f"grasp accuracy: {task} seed {seed} ({', '.join(m.name for m in todo)})")
                sds, note = sim_decision_states(base, seed, lead_frames=cfg.decision_lead_frames)
                # One prediction per (checkpoint, kind of generator) and state: the contact-flow generator on the
                # object queries (SurgFlow, Max Flow, ...), or Tool Flow's on the tools' jaw midpoints.
                preds: dict[tuple[str, bool], list] = {}
                for m in todo:
                    per_state = []
                    tool = m.grasp_rule == TOOL_FLOW_RULE
                    for i, ds in enumerate(sds):
                        pred = None
                        if m.checkpoint is not None:
                            pk = (m.checkpoint, tool)
                            if pk not in preds:
                                pcfg = replace(base, checkpoint=paths[m.checkpoint])
                                if tool:
                                    preds[pk] = tool_flow_predictions(pcfg, sds, seed)
                                else:
                                    pol = build_policy("model", pcfg, seed)
                                    pol.reset()
                                    preds[pk] = [pol.predict(s.observation, RolloutState(
                                        frames_elapsed=0, holding=0, points_world_m=s.points_world_m)) for s in sds]
                            pred = preds[pk][i]
                        sel = method_grasp_selection(m.grasp_rule, ds, pred, seed=cfg.seed, top_k=cfg.top_k)
                        per_state.append({"arm": ds.state.arm, "frame": ds.state.frame, "error_mm": sel.error_mm,
                                          **grasp_log_fields(ds, sel), **sel.detail})
                    rec = {"key": key(task, seed, m), "task": task, "seed": seed, "method": m.name,
                           "checkpoint": str(paths.get(m.checkpoint, "")) if m.checkpoint else "",
                           "states": per_state, "note": note}
                    with logf.open("a", encoding="utf-8") as f:
                        f.write(json.dumps(rec, default=_json_default) + "\n")
                    done[rec["key"]] = rec
            first = done[key(task, seed, gm[0])]
            if first["note"]:
                notes.append(f"{task}: {first['note']}")
            for i, s in enumerate(first["states"]):
                per = {m.name: done[key(task, seed, m)]["states"][i] for m in gm}
                tool = {name: r["tool_flow"] for name, r in per.items() if r.get("tool_flow") is not None}
                states.append({"task": task, "seed": seed, "arm": s["arm"], "frame": s["frame"],
                               "errors_mm": {name: _nan(r["error_mm"]) for name, r in per.items()},
                               **state_points(per), **({"tool_flow": tool} if tool else {})})
    return [m.name for m in gm], states, notes


def _nan(x) -> float:
    return math.nan if x is None else float(x)


def grasp_summary(methods: list[str], states: list[dict], *, seed: int) -> dict | None:
    """:func:`flowkit.train.metrics.grasp_point_summary` of the decision states (SurgFlow against every other
    grasp method on the same states); None without states or without ``surgflow``."""
    from flowkit.train.metrics import grasp_point_summary

    if not states or "surgflow" not in methods:
        return None
    errors = {m: np.array([s["errors_mm"][m] for s in states], np.float64) for m in methods}
    return grasp_point_summary(errors, np.array([s["task"] for s in states]), seed=seed)


def write_trials(path: Path, result: EvalResult) -> None:
    """Every trial and decision state of ``result`` as JSON lines, written to a temp file and renamed."""
    import os

    tmp = path.with_suffix(".jsonl.tmp")
    with tmp.open("w", encoding="utf-8") as f:
        for c in result.cells:
            for r in c.records:
                scored = c.task not in PICKUP_SCORED_TASKS or picked_up(r)
                f.write(json.dumps({"kind": "rollout", "method": c.method, "viewpoint": c.viewpoint,
                                    "scored": scored, **r}, default=_json_default) + "\n")
        for s in result.grasp_states:
            for m, e in s["errors_mm"].items():
                f.write(json.dumps({"kind": "decision_state", "method": m, "robot": result.config.robot,
                                    "task": s["task"], "seed": s["seed"], "arm": s["arm"], "frame": s["frame"],
                                    "error_mm": None if not math.isfinite(e) else e}) + "\n")
    os.replace(tmp, path)


def run_suite(cfg: EvalSuiteConfig, *, log: Callable[[str], None] | None = None) -> EvalResult:
    """Run (or resume) the suite ``cfg`` (module docstring), write ``trials.jsonl`` and return what it measured.

    Raises :class:`InputError` for a checkpoint folder that does not exist or evaluation seeds that overlap a
    checkpoint's training seeds; deploy's checks refuse a checkpoint that cannot drive a task."""
    log = log or (lambda s: None)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    methods, not_run, paths = _resolve(cfg)
    training = _check_seeds(cfg, paths)
    cells = _success(cfg, methods, paths, log)
    for name, why in not_run.items():
        m = get_method(name)
        if m.policy is not None:
            cells += [SuccessCell(name, t, v, "not run", why) for t in cfg.task_list for v in cfg.viewpoint_list]
    gm, states, notes = _grasp(cfg, methods, paths, log)
    result = EvalResult(config=cfg, methods=[m.name for m in methods], not_run=not_run, cells=cells,
                        grasp_methods=gm, grasp_states=states, grasp_summary=grasp_summary(gm, states, seed=cfg.seed),
                        grasp_notes=notes, training=[t.record() for t in training])
    write_trials(out / TRIALS_FILE, result)
    (out / "eval.json").write_text(json.dumps(asdict(cfg), indent=2, default=str, sort_keys=True) + "\n")
    return result
