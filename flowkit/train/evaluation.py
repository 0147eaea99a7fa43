"""``evaluate_checkpoint(cfg) -> EvalReport``: held-out evaluation of a trained generator (``flowkit train --eval-only``).

What it reports, on the validation episodes of the run's own split (same rule and seed as training):

- flow errors of k samples per frame (:func:`flowkit.train.metrics.split_flow_metrics`): mean of the
  per-sample ADE, minADE@k and the ADE of the averaged prediction, overall and split by what the query
  does (moving at t / static at t and moving later / static throughout), each beside the zero-motion and
  constant-velocity baselines and with its share of the targets;
- contact F1 against predicting contact everywhere;
- the grasp-point error at decision states (paper, "Grasp point accuracy"): the onset of each arm's first
  true grasp in the simulator's ``gt/`` (for ``needle_handover`` only the receiver's, the later one), the
  grasp point chosen by SurgFlow, Random and Max Flow (:func:`flowkit.train.metrics.select_grasp_points`)
  against the simulator's grasp point, Euclidean for tissue and along the needle arc for needles, with
  paired one-sided Wilcoxon tests (Holm) and bootstrap intervals. It needs the recordings
  (``recordings``); a dataset whose episodes have no reachable ``gt/`` gets this part skipped with a
  message saying why.

Validation rows are drawn per task (``val_samples`` per task, uniformly over the task's validation
frames, seeded), so every task is scored on the same number of states however long its episodes are.
"""

from __future__ import annotations

import json
import logging
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from flowkit.errors import ConfigError, InputError
from flowkit.model.config import Config, _check
from flowkit.train.data import FrameTable
from flowkit.train.metrics import (
    GRASP_METHODS,
    MAX_FLOW_TOP_K,
    arc_distance_m,
    fit_circle,
    grasp_point_summary,
    select_grasp_points,
)

log = logging.getLogger(__name__)

#: Simulator tasks whose grasp-point error is measured along the needle arc (the rest: Euclidean).
NEEDLE_TASKS = frozenset({"needle_pickup", "needle_handover"})
#: Tasks whose decision state is only the receiving arm's grasp (the later of the arms' first grasps).
RECEIVER_TASKS = frozenset({"needle_handover"})
#: Tasks where every method proposes two grasp points (one per arm) at a decision state.
TWO_CONTACT_TASKS = frozenset({"bimanual_reveal"})


@dataclass(frozen=True, kw_only=True)
class EvalConfig(Config):
    """``flowkit train DATASET --eval-only --checkpoint RUN``: evaluate a checkpoint on held-out episodes."""

    dataset: str
    """Root folder of the flowkit LeRobot dataset the run was trained on."""
    checkpoint: str
    """Run folder (``runs/NAME``, newest checkpoint), ``checkpoints/`` folder or a step folder."""
    recordings: str = ""
    """Folder holding the simulator recordings (``<name>/gt/`` or ``<task>/<name>/gt/``) the dataset's
    episodes came from; empty skips the grasp-point part."""
    val_samples: int = 500
    """Validation frames per task, drawn uniformly (seeded) across the task's validation episodes; a task
    with fewer frames uses them all."""
    samples: int = 5
    """k, samples per frame (minADE@k, the mean of samples and the averaged prediction use the same k)."""
    euler_steps: int = 0
    """Euler steps per sample; 0 uses the run's ``eval_euler_steps``."""
    batch_size: int = 0
    """Frames per forward pass; 0 uses the run's ``batch_size``."""
    seed: int = 0
    """Seeds the choice of validation frames, the sampling noise, Random's picks and the bootstrap (the
    train/validation split itself uses the run's seed)."""
    top_k: int = MAX_FLOW_TOP_K
    """Max Flow averages this many queries of largest predicted |flow| at the last step."""
    use_ema: bool = True
    """Evaluate the EMA weights (what validation during training scores)."""
    device: str = "auto"
    """``auto`` (cuda if available), ``cpu``, ``cuda`` or ``cuda:N``."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(bool(self.dataset), c, "dataset", self.dataset, "pass the dataset root folder")
        _check(bool(self.checkpoint), c, "checkpoint", self.checkpoint, "pass --checkpoint runs/NAME")
        for f in ("val_samples", "samples", "top_k"):
            _check(getattr(self, f) >= 1, c, f, getattr(self, f), "use a positive integer")
        for f in ("euler_steps", "batch_size"):
            _check(getattr(self, f) >= 0, c, f, getattr(self, f), "use >= 0 (0: the run's value)")


@dataclass
class DecisionState:
    """One decision state: the first frame of an arm's true grasp in a held-out episode."""

    episode: int
    """LeRobot episode index."""
    row: int
    """Row of the frame in the :class:`~flowkit.train.data.FrameTable`."""
    frame: int
    """Frame index t within the episode (= the recording's frame)."""
    arm: str
    task: str
    """Simulator task name (``meta.json: task_name``)."""
    grasp_point_m: np.ndarray
    """(3,) the simulator's grasp point, metres, object frame."""
    needle_circle: tuple[np.ndarray, np.ndarray, float] | None = None
    """(centre (3,) m object frame, normal, radius m) of the needle at t, for the arc distance; None for tissue."""


@dataclass
class EvalReport:
    """What :func:`evaluate_checkpoint` measured (``to_json`` is the ``--out`` file)."""

    checkpoint: str
    samples: int
    rows_per_task: dict[str, int]
    flow: dict[str, float]
    """:func:`flowkit.train.metrics.validation_metrics` of the validation rows."""
    flow_per_task: dict[str, dict[str, float]] = field(default_factory=dict)
    grasp: dict | None = None
    """:func:`flowkit.train.metrics.grasp_point_summary` of the decision states, or None when skipped."""
    grasp_skipped: str = ""
    """Why the grasp-point part was skipped (empty when it ran)."""
    decision_states: list[dict] = field(default_factory=list)
    """Per decision state: episode, frame, arm, task and each method's error (mm)."""

    def to_json(self) -> dict:
        """A JSON-ready dict (NaN written as null)."""

        def clean(x):
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, (float, np.floating)):
                return None if not math.isfinite(float(x)) else float(x)
            if isinstance(x, np.integer):
                return int(x)
            return x

        return clean(self.__dict__)


# --- validation rows ------------------------------------------------------------------------------------


def episode_tasks(root: str | Path, episodes: np.ndarray) -> dict[int, str]:
    """Task string of each episode: ``meta/flowkit/episode_*.json: task``, else LeRobot's ``meta/episodes``
    ``tasks`` (first entry), else ``"default"``."""
    from flowkit.dataset.meta import read_episode_metas

    metas = read_episode_metas(root)
    out = {int(e): str(metas[int(e)]["task"]) for e in episodes if int(e) in metas and metas[int(e)].get("task")}
    missing = [int(e) for e in episodes if int(e) not in out]
    if missing:
        try:
            from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

            meta = LeRobotDatasetMetadata(Path(root).name, root=Path(root))
            for e in missing:
                tasks = meta.episodes[e]["tasks"]
                out[e] = str(tasks[0]) if len(tasks) else "default"
        except (OSError, KeyError, IndexError, TypeError, ValueError) as exc:  # still evaluable as one task
            log.warning("%s: no per-episode tasks (%s); treating all episodes as one task", root, exc)
    return {int(e): out.get(int(e), "default") for e in episodes}


def validation_rows(rows: np.ndarray, row_tasks: np.ndarray, *, per_task: int, seed: int) -> np.ndarray:
    """At most ``per_task`` rows of each task, drawn uniformly without replacement (seeded by ``seed`` and
    the task's order), sorted. Rows of a task with fewer frames are all kept.

    Args:
        rows: (R,) candidate rows (the validation episodes' frames).
        row_tasks: (R,) task of each candidate row.
    """
    rows, row_tasks = np.asarray(rows), np.asarray(row_tasks).astype(str)
    out = []
    for i, task in enumerate(sorted(set(row_tasks.tolist()))):
        r = rows[row_tasks == task]
        if len(r) > per_task:
            r = np.random.default_rng([seed, i]).choice(r, size=per_task, replace=False)
        out.append(r)
    return np.sort(np.concatenate(out)) if out else np.zeros(0, np.int64)


def frame_indices(table: FrameTable) -> np.ndarray:
    """(F,) frame index of every row within its episode (rows of an episode are stored in frame order;
    checked against ``prev_row``)."""
    out = np.zeros(len(table), np.int64)
    for e in np.unique(table.episode):
        r = np.flatnonzero(table.episode == e)
        if len(r) > 1 and not np.array_equal(table.prev_row[r[1:]], r[:-1]):
            raise InputError(f"{table.root}: episode {int(e)}'s frames are not stored in frame order; "
                             "re-export the dataset with flowkit's writer")
        out[r] = np.arange(len(r))
    return out


# --- decision states from the simulator's gt/ ------------------------------------------------------------


def find_recording(recordings: Path, source: str) -> Path | None:
    """The recording folder ``source`` under ``recordings`` (``source/``, ``*/source/`` or ``*/*/source/``)
    that has a ``gt/`` folder, or None."""
    for pattern in (source, f"*/{source}", f"*/*/{source}"):
        for p in sorted(recordings.glob(pattern)):
            if (p / "gt").is_dir():
                return p
    return None


def grasp_onsets(contact_gt: np.ndarray, arms: list[str], task: str) -> list[tuple[str, int]]:
    """(arm, t) of each decision state: the first frame at which arm a holds the object (any gt contact
    of that arm, ``gt/contact.npy`` (T, M, A)); only the receiver's (the later onset) for
    :data:`RECEIVER_TASKS`. Arms that never grasp give none."""
    held = np.asarray(contact_gt, bool).any(axis=1)  # (T, A)
    onsets = []
    for a, arm in enumerate(arms[: held.shape[1]]):
        t = np.flatnonzero(held[:, a])
        if t.size:
            onsets.append((arm, int(t[0])))
    if task in RECEIVER_TASKS and len(onsets) > 1:
        onsets = [max(onsets, key=lambda x: x[1])]
    return onsets


def decision_states(table: FrameTable, episodes: tuple[int, ...], recordings: Path,
                    min_cloud_points: int = 1) -> tuple[list[DecisionState], list[str]]:
    """Decision states of the held-out ``episodes`` from their recordings' ``gt/``, and a note per episode
    that had none (no source name, no recording, frame-count mismatch, no grasp)."""
    from flowkit.dataset.meta import read_episode_metas

    metas = read_episode_metas(table.root)
    frames = frame_indices(table)
    states: list[DecisionState] = []
    notes: list[str] = []
    for e in episodes:
        meta = metas.get(int(e))
        if meta is None or not meta.get("source"):
            notes.append(f"episode {e}: no meta/flowkit/episode_{int(e):06d}.json source name")
            continue
        rec = find_recording(recordings, str(meta["source"]))
        if rec is None:
            notes.append(f"episode {e}: recording {meta['source']!r} with gt/ not found under {recordings}")
            continue
        gt = rec / "gt"
        try:
            rec_meta = json.loads((rec / "meta.json").read_text())
            outcome = json.loads((gt / "outcome.json").read_text())
            contact = np.load(gt / "contact.npy")
            tracks = np.load(gt / "tracks_world_m.npy", mmap_mode="r")
        except (OSError, ValueError) as exc:
            notes.append(f"episode {e}: {gt} unreadable ({exc})")
            continue
        rows = np.flatnonzero(table.episode == e)
        if contact.shape[0] != len(rows):
            notes.append(f"episode {e}: {gt} has {contact.shape[0]} frames, the dataset {len(rows)}")
            continue
        task = str(rec_meta.get("task_name", ""))
        origin = np.asarray(meta["origin_world_m"], np.float64)
        points = outcome.get("grasp_point_world_m") or {}
        found = False
        for arm, t in grasp_onsets(contact, list(rec_meta.get("arms", [])), task):
            if points.get(arm) is None:
                continue
            row = int(rows[frames[rows] == t][0])
            if table.count[row] < min_cloud_points:
                continue
            circle = fit_circle(np.asarray(tracks[t], np.float64) - origin) if task in NEEDLE_TASKS else None
            # Eq. frame chain: the object frame is the world translated by the episode's origin.
            states.append(DecisionState(episode=int(e), row=row, frame=t, arm=arm, task=task,
                                        grasp_point_m=np.asarray(points[arm], np.float64) - origin,
                                        needle_circle=circle))
            found = True
        if not found:
            notes.append(f"episode {e}: no arm grasps the object in {gt}")
    return states, notes


def grasp_selections(state: DecisionState, queries_m: np.ndarray, flow_m: np.ndarray, contact: np.ndarray, *,
                     seed: int, top_k: int = MAX_FLOW_TOP_K) -> dict[str, tuple[np.ndarray, float]]:
    """Each method's grasp points at one decision state and their error: ``{method: (points_obj_m, error_mm)}``.

    ``points_obj_m``: (n, 3) metres, object frame (n <= 2 for :data:`TWO_CONTACT_TASKS`, 0 rows when no query is
    usable, then the error is NaN); the error is :func:`grasp_point_error_mm` (the nearest proposal's, along the arc
    for needles, Euclidean for tissue)."""
    n = grasp_proposals(state.task)
    out = {}
    for method in GRASP_METHODS:
        rng = np.random.default_rng([seed, state.episode, state.frame, zlib.crc32(state.arm.encode())])
        pts = select_grasp_points(method, queries_m, flow_m, contact, n_points=n, rng=rng, top_k=top_k)
        out[method] = (pts, grasp_point_error_mm(state, pts))
    return out


def grasp_proposals(task: str) -> int:
    """How many grasp points every rule proposes at a decision state of ``task``: 2 for
    :data:`TWO_CONTACT_TASKS` (bimanual_reveal: one per contact), else 1."""
    return 2 if task in TWO_CONTACT_TASKS else 1


def grasp_point_error_mm(state: DecisionState, points_obj_m: np.ndarray) -> float:
    """The error (mm) of a rule's proposals at ``state``: the nearest proposal's distance to the simulator's grasp
    point, along the needle arc (:func:`arc_distance_m`) when ``state.needle_circle`` is set, else Euclidean;
    NaN for no proposal. ``points_obj_m``: (n, 3) metres, object frame."""
    pts = np.asarray(points_obj_m, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return math.nan
    if state.needle_circle is not None:
        d = [arc_distance_m(p, state.grasp_point_m, *state.needle_circle) for p in pts]
    else:
        d = [float(np.linalg.norm(p - state.grasp_point_m)) for p in pts]
    return 1000.0 * min(d)


def grasp_errors(state: DecisionState, queries_m: np.ndarray, flow_m: np.ndarray, contact: np.ndarray, *,
                 seed: int, top_k: int = MAX_FLOW_TOP_K) -> dict[str, float]:
    """Each method's grasp-point error at one decision state, mm (the nearest of its proposals for
    :data:`TWO_CONTACT_TASKS`); needles along the arc (:func:`arc_distance_m`), tissue Euclidean. The points
    themselves: :func:`grasp_selections`."""
    return {m: e for m, (_, e) in grasp_selections(state, queries_m, flow_m, contact, seed=seed, top_k=top_k).items()}


# --- the evaluation ---------------------------------------------------------------------------------------


def _run_config(ckpt: Path):
    from flowkit.model.checkpoint import CONFIG_FILE
    from flowkit.train.config import TrainConfig

    path = ckpt / CONFIG_FILE
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise InputError(f"{path}: cannot read the run's config ({exc}); point --checkpoint at a run folder") from exc
    if "data" not in data:
        log.warning("%s: no training config (data split, seed); using TrainConfig defaults for the split", path)
    return TrainConfig.from_dict({k: v for k, v in data.items() if k != "dataset"}, where=str(path))


def evaluate_checkpoint(cfg: EvalConfig) -> EvalReport:
    """Evaluate ``cfg.checkpoint`` on the held-out episodes of ``cfg.dataset`` (see the module docstring).

    Raises :class:`InputError` / :class:`ConfigError` for a bad checkpoint, a dataset without validation
    episodes or a horizon mismatch.
    """
    import torch

    from flowkit.model.checkpoint import load_generator, resolve_checkpoint
    from flowkit.train.data import load_frame_table, split_episodes
    from flowkit.train.distributed import DistInfo
    from flowkit.train.metrics import validation_metrics
    from flowkit.train.trainer import _device, sample_validation, validation_targets

    ckpt = resolve_checkpoint(cfg.checkpoint)
    run = _run_config(ckpt)
    if run.data.targets != "contact_flow":
        raise ConfigError(
            f"{ckpt}: a Tool Flow generator (config.yaml data.targets: {run.data.targets}); --eval-only scores the "
            "object queries' contact flow, which it does not predict. Its validation metrics on the tools' jaw "
            "midpoints are in the run's metrics.csv; its closed loop: flowkit deploy --policy tool_flow")
    changes = {"seed": cfg.seed, "device": cfg.device}
    if cfg.euler_steps:
        changes["eval_euler_steps"] = cfg.euler_steps
    if cfg.batch_size:
        changes["batch_size"] = cfg.batch_size
    table = load_frame_table(cfg.dataset)
    if table.horizon != run.model.horizon:
        raise ConfigError(f"{table.root}: contact_flow has horizon H={table.horizon} but the checkpoint {ckpt} "
                          f"predicts H={run.model.horizon}; evaluate on the dataset the run was trained on")
    split = split_episodes(table, run.data.val_fraction, run.seed, min_cloud_points=run.data.min_cloud_points)
    if len(split.val_rows) == 0:
        raise InputError(f"{table.root}: the run's split (data.val_fraction={run.data.val_fraction}, seed "
                         f"{run.seed}) holds out no episode; evaluation needs at least 2 episodes")
    tasks = episode_tasks(table.root, np.asarray(split.val_episodes))
    row_tasks = np.array([tasks[int(e)] for e in table.episode[split.val_rows]])
    rows = validation_rows(split.val_rows, row_tasks, per_task=cfg.val_samples, seed=cfg.seed)

    states: list[DecisionState] = []
    skipped = ""
    if not cfg.recordings:
        skipped = "no --recordings folder given: the true grasp points live in the simulator's gt/"
    elif not Path(cfg.recordings).is_dir():
        skipped = f"--recordings {cfg.recordings}: not a folder"
    else:
        states, notes = decision_states(table, split.val_episodes, Path(cfg.recordings),
                                        min_cloud_points=run.data.min_cloud_points)
        for n in notes:
            log.warning("grasp-point error: %s", n)
        if not states:
            skipped = f"no decision state found ({len(notes)} held-out episodes without one; first: " \
                      f"{notes[0] if notes else '-'})"
    all_rows = np.unique(np.concatenate([rows, np.array([s.row for s in states], np.int64)]))

    run = run.replace(**changes)
    device = _device(run, DistInfo())
    torch.manual_seed(cfg.seed)
    model = load_generator(ckpt, use_ema=cfg.use_ema, device=device)
    flows, contacts, loss = sample_validation(model, table, all_rows, run, device, samples=cfg.samples)
    where = {int(r): i for i, r in enumerate(all_rows)}
    sel = np.array([where[int(r)] for r in rows])
    targets = validation_targets(table, rows)
    flow = validation_metrics(flows[:, sel], contacts[:, sel], *targets)
    flow["val_loss"] = loss
    rt = np.array([tasks[int(e)] for e in table.episode[rows]])
    per_task = {}
    if len(set(rt.tolist())) > 1:
        for t in sorted(set(rt.tolist())):
            m = rt == t
            per_task[t] = validation_metrics(flows[:, sel[m]], contacts[:, sel[m]],
                                             *validation_targets(table, rows[m]))
    report = EvalReport(checkpoint=str(ckpt), samples=cfg.samples,
                        rows_per_task={t: int((rt == t).sum()) for t in sorted(set(rt.tolist()))},
                        flow=flow, flow_per_task=per_task, grasp_skipped=skipped)
    if states:
        errs = {m: [] for m in GRASP_METHODS}
        for s in states:
            i = where[s.row]
            e = grasp_errors(s, table.queries[s.row], flows[:, i].mean(0), contacts[:, i].mean(0),
                             seed=cfg.seed, top_k=cfg.top_k)
            for m in GRASP_METHODS:
                errs[m].append(e[m])
            report.decision_states.append({"episode": s.episode, "frame": s.frame, "arm": s.arm, "task": s.task,
                                           **{f"{m}_error_mm": e[m] for m in GRASP_METHODS}})
        report.grasp = grasp_point_summary({m: np.asarray(v) for m, v in errs.items()},
                                           np.array([s.task for s in states]), seed=cfg.seed)
    return report
