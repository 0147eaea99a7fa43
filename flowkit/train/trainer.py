"""``train(cfg) -> TrainResult``: flow-matching training of the contact-flow generator (Eqs. 7-8).

The runner owns I/O: it reads the dataset, writes ``runs/NAME/{config.yaml, metrics.csv, checkpoints/}``
and shows progress. Every random choice of a step (batch order, augmentation, noise, tau) is drawn from
generators seeded by (seed, step) and, per sample, its position in the step's global batch, so a run resumed
from a checkpoint continues exactly the run that was killed (same step count, same learning rate, same data
order, bit-identical weights on the CPU), and a run on W processes with ``batch_size`` b draws what one process
with ``batch_size`` W * b draws (see :mod:`flowkit.train.distributed`).
"""

from __future__ import annotations

import copy
import csv
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data.distributed import DistributedSampler

from flowkit.errors import ConfigError, InputError
from flowkit.model.checkpoint import NORMALIZATION_FILE
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.normalization import Normalization
from flowkit.train.augment import mask_patches, random_rotations, rotate_batch
from flowkit.train.checkpoint import (
    best_checkpoint_info,
    is_better,
    latest_checkpoint,
    load_checkpoint,
    save_best,
    save_checkpoint,
    write_text_atomic,
)
from flowkit.train.config import TrainConfig
from flowkit.train.data import Batch, FrameTable, Split, load_frame_table, split_episodes
from flowkit.train.distributed import DistInfo, all_reduce_sum, barrier, cleanup, init_distributed
from flowkit.train.loss import flow_matching_path, loss_weights, weighted_mse
from flowkit.train.metrics import BASELINE_NAMES, METRIC_NAMES, SPLIT_METRIC_NAMES, validation_metrics

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.csv"
SAMPLE_METRIC_NAMES: tuple[str, ...] = ("sample_ade_mm", "sample_fde_mm")
METRICS_COLUMNS: tuple[str, ...] = (
    "step", "lr", "train_loss", "val_loss", *METRIC_NAMES, *SAMPLE_METRIC_NAMES, *BASELINE_NAMES, "samples_per_s",
    *SPLIT_METRIC_NAMES,
)


@dataclass
class TrainResult:
    """What a run produced."""

    run_dir: Path
    step: int
    """Final step reached."""
    checkpoint: Path
    """The final checkpoint folder (what ``latest`` names)."""
    final_loss: float
    """Mean training loss over the last logging window."""
    val_metrics: dict[str, float] = field(default_factory=dict)
    """Metrics of the final validation (empty without a validation split)."""
    losses: list[tuple[int, float]] = field(default_factory=list)
    """(step, training loss) of every step run in this process."""
    best: dict | None = None
    """``checkpoints/best/best.json`` (step, metric, value) when the run keeps a best checkpoint."""


def step_seed(seed: int, step: int, index: int = 0, stream: int = 0) -> int:
    """A 63-bit seed for (run seed, step, index, stream): the only source of per-step randomness."""
    return int(np.random.SeedSequence([seed, step, index, stream]).generate_state(2, dtype=np.uint64)[0] >> 1)


def sample_generators(seed: int, step: int, n: int, dist: DistInfo) -> list[torch.Generator]:
    """One CPU generator for each of this rank's ``n`` samples of ``step``, seeded by the sample's position
    ``rank + world_size * j`` in the step's global batch (the order :class:`BatchOrder` / ``DistributedSampler``
    deal the samples in), so the draws do not depend on how many processes share the batch."""
    return [torch.Generator().manual_seed(step_seed(seed, step, dist.rank + dist.world_size * j)) for j in range(n)]


def lr_factor(step: int, *, total: int, warmup: int, min_ratio: float) -> float:
    """Linear warmup to 1 over ``warmup`` steps, then cosine decay to ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


class BatchOrder:
    """Step-addressable data order: epoch ``e`` is ``DistributedSampler(seed).set_epoch(e)``'s permutation,
    consumed ``batch_size`` at a time and carried over epoch boundaries (so any step's batch is known
    without replaying the run). The sampler gives rank r every W-th entry of one permutation, so with W
    ranks the step's global batch is one process's batch of W * ``batch_size`` when the number of training
    frames is a multiple of W (otherwise ``drop_last`` leaves out the remainder of each epoch)."""

    def __init__(self, n: int, batch_size: int, seed: int, dist: DistInfo):
        self.sampler = DistributedSampler(
            range(n), num_replicas=dist.world_size, rank=dist.rank, shuffle=True, seed=seed,
            drop_last=dist.world_size > 1,
        )
        self.per_epoch = len(self.sampler)
        if self.per_epoch == 0:
            raise InputError(f"only {n} training frames for {dist.world_size} processes; add data or use fewer GPUs")
        self.batch_size = batch_size
        self._cache: dict[int, np.ndarray] = {}

    def _epoch(self, e: int) -> np.ndarray:
        if e not in self._cache:
            self.sampler.set_epoch(e)
            self._cache = {e: np.fromiter(iter(self.sampler), dtype=np.int64)}
        return self._cache[e]

    def indices(self, step: int) -> np.ndarray:
        """Positions (into the training rows) of ``step``'s batch."""
        start = step * self.batch_size
        out = []
        while len(out) < self.batch_size:
            e, off = divmod(start + len(out), self.per_epoch)
            perm = self._epoch(e)
            out.extend(perm[off : off + self.batch_size - len(out)].tolist())
        return np.asarray(out, dtype=np.int64)


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or "embed" in name else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model, parameter-wise."""
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm.detach(), 1.0 - decay)


def augment_batch(batch: Batch, cfg: TrainConfig, generator: torch.Generator) -> Batch:
    """Rotation (clouds, queries, displacement targets) then Point-MAE patch masking, per ``cfg.augment``."""
    a = cfg.augment
    b = batch.cloud_now.shape[0]
    if a.rotation != "none":
        batch = rotate_batch(batch, random_rotations(b, a.rotation, max_angle_deg=a.max_angle_deg, generator=generator))
    if a.mask_patches:
        prev, now, keep_prev, keep_now = mask_patches(
            batch.cloud_prev, batch.cloud_now, num_patches=a.num_patches, mask_ratio=a.mask_ratio,
            prob=a.mask_prob, generator=generator, return_keep=True,
        )
        changes = {"cloud_prev": prev, "cloud_now": now}
        if batch.real_prev is not None:  # refilled rows are copies, not real points (motion cue)
            changes.update(real_prev=batch.real_prev & keep_prev, real_now=batch.real_now & keep_now)
        batch = batch.replace(**changes)
    return batch


def _sample(batch: Batch, i: int) -> Batch:
    return Batch(**{k: None if v is None else v[i : i + 1] for k, v in batch.__dict__.items()})


def augment_samples(batch: Batch, cfg: TrainConfig, generators: list[torch.Generator]) -> Batch:
    """:func:`augment_batch` of each sample alone, sample i drawing from ``generators[i]``: a sample's
    augmentation depends on its generator only, not on the rest of its batch (see :func:`sample_generators`)."""
    if cfg.augment.rotation == "none" and not cfg.augment.mask_patches:
        return batch
    parts = [augment_batch(_sample(batch, i), cfg, g) for i, g in enumerate(generators)]
    return Batch(**{k: None if getattr(parts[0], k) is None else torch.cat([getattr(q, k) for q in parts])
                    for k in batch.__dict__})


def training_loss(model: torch.nn.Module, core: ContactFlowGenerator, batch: Batch, cfg: TrainConfig,
                  generator: torch.Generator | list[torch.Generator], *, dist: DistInfo | None = None) -> torch.Tensor:
    """One Monte-Carlo estimate of Eq. 8 on ``batch`` (noise and tau drawn on the CPU).

    ``generator``: one generator for the batch, or one per sample (sample i's noise then tau come from
    ``generator[i]``). With ``dist`` enabled (DDP) the weighted sum is divided by the weight of the whole
    global batch over the world size: DDP averages the ranks' gradients, so their mean is then the gradient
    of Eq. 8 on the global batch, where each rank's own ``weighted_mse`` would weigh ranks, not samples, equally.
    """
    b = batch.target.shape[0]
    if isinstance(generator, torch.Generator):
        noise = torch.randn(batch.target.shape, generator=generator)
        tau = torch.rand(b, generator=generator)
    else:
        if len(generator) != b:
            raise ValueError(f"training_loss: {len(generator)} generators for a batch of {b}; pass one per sample")
        draws = [(torch.randn((1, *batch.target.shape[1:]), generator=g), torch.rand(1, generator=g)) for g in generator]
        noise, tau = torch.cat([d[0] for d in draws]), torch.cat([d[1] for d in draws])
    noise, tau = noise.to(batch.target.device), tau.to(batch.target.device)
    y = core.standardize(batch.target)
    y_tau, u = flow_matching_path(y, noise, tau)  # Eq. 7
    v = model(batch.cloud_prev, batch.cloud_now, batch.queries, y_tau, tau, **batch.model_inputs())
    lc = cfg.loss
    w = loss_weights(
        batch.target, batch.valid, batch.visibility, occluded_flow_weight=lc.occluded_flow_weight,
        magnitude_scale_m=lc.magnitude_scale_m, magnitude_cap=lc.magnitude_cap, contact_weight=lc.contact_weight,
        sample_valid=batch.sample_valid, contact_valid=batch.contact_weight_mask,
    )
    if dist is None or not dist.enabled:
        return weighted_mse(v, u, w)  # Eq. 8
    total = all_reduce_sum(dist, w.sum())
    return (w * (v - u).square()).sum() * dist.world_size / total.clamp_min(1e-8)  # Eq. 8 over the global batch


def _val_rows(split: Split, max_samples: int) -> np.ndarray:
    rows = split.val_rows
    if len(rows) > max_samples:
        rows = rows[np.linspace(0, len(rows) - 1, max_samples).round().astype(np.int64)]
    return rows


def validation_targets(table: FrameTable, rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """(target, valid, q_t, q_{t-1}, contact_valid) of ``rows``; non-finite targets count as invalid (both masks)
    and are zeroed, as in :meth:`FrameTable.batch`. q_{t-1} is the query row of P_{t-1} (``prev_row``), so q_t at an
    episode's first frame. ``contact_valid``: where the contact channel is supervised (it includes hidden
    queries held by Eq. 4), ``valid`` for datasets written before that field."""
    target, queries = table.target[rows], table.queries[rows]
    finite = np.isfinite(target).all(-1)
    valid, target = table.valid[rows] * finite, np.where(finite[..., None], target, 0.0)
    contact_valid = (table.valid if table.contact_valid is None else table.contact_valid)[rows] * finite
    return target, valid, queries, table.queries[table.prev_row[rows]], contact_valid


@torch.no_grad()
def sample_validation(model: ContactFlowGenerator, table: FrameTable, rows: np.ndarray, cfg: TrainConfig,
                      device: torch.device, *, samples: int | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """k samples of contact flow for every row (no augmentation, noise fixed by ``cfg.seed``), and the loss.

    ``samples`` (default ``cfg.eval_samples``) samples per frame, ``cfg.eval_euler_steps`` Euler steps each,
    z_t computed once per frame.

    Returns:
        flows (S, M, K, H, 3) float32 metres, contacts (S, M, K, H) float32, and the Eq. 8 loss on the rows.
    """
    model.eval()
    samples = cfg.eval_samples if samples is None else samples
    flows, contacts, losses, weights = [], [], [], []
    for i in range(0, len(rows), cfg.batch_size):
        batch = table.batch(rows[i : i + cfg.batch_size], min_cloud_points=cfg.data.min_cloud_points).to(device)
        g = torch.Generator().manual_seed(step_seed(cfg.seed, i, 0, stream=99))
        losses.append(float(training_loss(model, model, batch, cfg, g)) * len(batch.target))
        weights.append(len(batch.target))
        cond = model.encode(batch.cloud_prev, batch.cloud_now, batch.queries, **batch.model_inputs())
        kv = model.velocity.key_values(cond)
        fs, cs = [], []
        for _ in range(samples):
            noise = torch.randn(batch.target.shape, generator=g).to(device)
            f, c = model.integrate(cond, noise, steps=cfg.eval_euler_steps, kv=kv)
            fs.append(f)
            cs.append(c)
        flows.append(torch.stack(fs).cpu().numpy())
        contacts.append(torch.stack(cs).cpu().numpy())
    return np.concatenate(flows, axis=1), np.concatenate(contacts, axis=1), sum(losses) / max(1, sum(weights))


@torch.no_grad()
def evaluate(model: ContactFlowGenerator, table: FrameTable, rows: np.ndarray, cfg: TrainConfig,
             device: torch.device, *, samples: int | None = None) -> dict[str, float]:
    """Validation of ``model`` on ``rows`` (no augmentation, fixed noise).

    Returns the Eq. 8 loss (``val_loss``) and :func:`flowkit.train.metrics.validation_metrics` of
    ``samples`` (default ``cfg.eval_samples``) samples per frame: the metrics of their mean, the first
    sample alone, the trivial baselines, minADE@k and the flow errors split by query state (moving /
    static then moving / static) beside zero-motion and constant-velocity baselines.
    """
    flows, contacts, loss = sample_validation(model, table, rows, cfg, device, samples=samples)
    out = validation_metrics(flows, contacts, *validation_targets(table, rows))
    if cfg.data.targets == "tool":
        # The grasp point is an object query; a Tool Flow run's queries are the jaw midpoints (one per tool), so
        # its "grasp" errors would compare tools, not grasp points: not reported (flowkit eval's Table II has them).
        out = {k: v for k, v in out.items() if "grasp" not in k}
    out["val_loss"] = loss
    return out


class _MetricsCSV:
    """``metrics.csv`` with a fixed header; on resume rows after the resumed step are dropped."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.is_file():
            with path.open() as f:
                kept = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            self._write_all(kept)
        elif not path.is_file() or resume_step is None:
            self._write_all([])

    def _write_all(self, rows: list[dict]) -> None:
        tmp = self.path.with_suffix(".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRICS_COLUMNS)
            w.writeheader()
            w.writerows(rows)
        tmp.replace(self.path)

    def append(self, row: dict[str, float]) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=METRICS_COLUMNS).writerow(
                {k: ("" if row.get(k) is None else row[k]) for k in METRICS_COLUMNS}
            )


def _device(cfg: TrainConfig, dist: DistInfo) -> torch.device:
    if dist.enabled and torch.cuda.is_available():
        return torch.device("cuda", dist.local_rank)
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"TrainConfig.device = {cfg.device!r} but no CUDA device is visible; use device: cpu")
    return torch.device(cfg.device)


def _prepare_run_dir(cfg: TrainConfig, dist: DistInfo) -> Path | None:
    """The checkpoint to resume from (or None); creates/clears the run folder on rank 0."""
    run_dir = cfg.run_dir
    ckpt = latest_checkpoint(run_dir) if run_dir.exists() else None
    if cfg.resume:
        if ckpt is None:
            log.warning("%s: nothing to resume (no checkpoints/latest); starting a new run", run_dir)
        return ckpt
    if run_dir.exists() and any(run_dir.iterdir()):
        if not cfg.overwrite:
            raise ConfigError(
                f"{run_dir}: run folder exists; set resume: true to continue it, overwrite: true to replace it, "
                "or choose another name"
            )
        barrier(dist)  # every rank has looked before rank 0 deletes
        if dist.is_main:
            shutil.rmtree(run_dir)
    barrier(dist)
    return None


TRAIN_SCALARS: tuple[str, ...] = ("train_loss", "lr", "samples_per_s")
VAL_SCALARS: tuple[str, ...] = ("val_loss", *METRIC_NAMES, *SAMPLE_METRIC_NAMES, *BASELINE_NAMES, *SPLIT_METRIC_NAMES)


def _log_eval_checkpoint(done, window, n_window, t_window, cfg, ema, table, val_rows, device, scheduler,
                         metrics_csv, rr_log, run_dir, config_yaml) -> dict[str, float] | None:
    """Rank-0 bookkeeping after step ``done``: metrics.csv/rerun rows and validation; returns val metrics."""
    row: dict[str, float] = {}
    val = None
    if done % cfg.log_every == 0 or done == cfg.steps:
        dt = time.perf_counter() - t_window
        row.update(train_loss=float(np.mean(window[-cfg.log_every:])), samples_per_s=n_window / max(dt, 1e-9))
    if len(val_rows) and (done % cfg.eval_every == 0 or done == cfg.steps):
        val = evaluate(ema, table, val_rows, cfg, device)
        row.update(val)
        if cfg.best_metric and cfg.best_metric in val:
            best = best_checkpoint_info(run_dir)
            value = float(val[cfg.best_metric])
            if is_better(cfg.best_metric, value, None if best is None or best.get("metric") != cfg.best_metric
                         else float(best["value"])):
                save_best(run_dir, done, metric=cfg.best_metric, value=value, ema=ema, config_yaml=config_yaml)
    if row:
        row.update(step=done, lr=scheduler.get_last_lr()[0])
        metrics_csv.append(row)
        if rr_log is not None:
            rr_log.log(done, {k: row[k] for k in TRAIN_SCALARS if k in row}, prefix="train")
            rr_log.log(done, {k: row[k] for k in VAL_SCALARS if k in row}, prefix="val")
    return val


def train(cfg: TrainConfig) -> TrainResult:
    """Train the contact-flow generator described by ``cfg`` (see the module docstring).

    Returns a :class:`TrainResult`; raises :class:`InputError` / :class:`ConfigError` for a bad dataset or
    config, before any output is written.
    """
    if not cfg.dataset:
        raise ConfigError("TrainConfig.dataset is empty; pass the dataset root folder (flowkit train DATASET)")
    dist = init_distributed()
    try:
        return _train(cfg, dist)
    except KeyboardInterrupt:
        log.error("interrupted; resume with: flowkit train %s --out %s --resume", cfg.dataset, cfg.run_dir)
        raise
    finally:
        cleanup(dist)


def _train(cfg: TrainConfig, dist: DistInfo) -> TrainResult:
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    device = _device(cfg, dist)
    if cfg.data.targets == "tool":  # the Tool Flow baseline: the tools' jaw midpoints are the queries
        from flowkit.train.tool_flow import load_tool_training_table

        table, cfg = load_tool_training_table(cfg)  # cfg.data.tools resolved: config.yaml records them
    else:
        table = load_frame_table(cfg.dataset, cfg.repo_id)
    if table.horizon != cfg.model.horizon:
        raise ConfigError(
            f"{table.root}: contact_flow has horizon H={table.horizon} but model.horizon={cfg.model.horizon}; "
            f"set model.horizon: {table.horizon}"
        )
    split = split_episodes(table, cfg.data.val_fraction, cfg.seed, min_cloud_points=cfg.data.min_cloud_points)
    resume_from = _prepare_run_dir(cfg, dist)
    run_dir = cfg.run_dir
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)

    if resume_from is not None:
        norm = Normalization.from_json(resume_from / NORMALIZATION_FILE)
    else:
        rows = split.train_rows
        norm = Normalization.from_targets(table.target[rows], table.valid[rows])

    torch.manual_seed(cfg.seed)
    core = ContactFlowGenerator(cfg.model, norm).to(device)
    ema = copy.deepcopy(core).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    o = cfg.optim
    optimizer = torch.optim.AdamW(_param_groups(core, o.weight_decay), lr=o.lr, betas=o.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total=cfg.steps, warmup=o.warmup_steps, min_ratio=o.min_lr_ratio)
    )
    start = 0
    if resume_from is not None:
        start = load_checkpoint(resume_from, model=core, ema=ema, optimizer=optimizer, scheduler=scheduler)
        log.info("resumed %s at step %d", resume_from, start)
    config_yaml = cfg.to_yaml()
    if dist.is_main:
        write_text_atomic(run_dir / "config.yaml", config_yaml)
        norm.to_json(run_dir / NORMALIZATION_FILE)

    model: torch.nn.Module = core
    if dist.enabled:
        model = torch.nn.parallel.DistributedDataParallel(
            core, device_ids=[dist.local_rank] if device.type == "cuda" else None
        )
    order = BatchOrder(len(split.train_rows), cfg.batch_size, cfg.seed, dist)
    val_rows = _val_rows(split, cfg.data.max_val_samples)
    metrics_csv = _MetricsCSV(run_dir / METRICS_FILE, start if resume_from is not None else None) if dist.is_main else None
    rr_log = None
    if cfg.rerun and dist.is_main:
        from flowkit.viz.train import TrainRerunLogger

        rr_log = TrainRerunLogger(run_dir / "metrics.rrd", run_name=cfg.name)

    losses: list[tuple[int, float]] = []
    window: list[float] = []
    val_metrics: dict[str, float] = {}
    last_ckpt = resume_from
    t_window = time.perf_counter()
    n_window = 0
    progress = None
    if cfg.progress and dist.is_main:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        progress = Progress(TextColumn("[bold]train[/]"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("loss {task.fields[loss]}"), TimeRemainingColumn())
        task = progress.add_task("train", total=cfg.steps, completed=start, loss="-")
        progress.start()
    try:
        core.train()
        end = cfg.steps if cfg.stop_after_steps == 0 else min(cfg.steps, start + cfg.stop_after_steps)
        for step in range(start, end):
            batch = table.batch(split.train_rows[order.indices(step)], min_cloud_points=cfg.data.min_cloud_points)
            gens = sample_generators(cfg.seed, step, len(batch.target), dist)
            batch = augment_samples(batch, cfg, gens).to(device)
            loss = training_loss(model, core, batch, cfg, gens, dist=dist)
            # the global batch's loss: every rank sees the same value, so all of them raise together
            lv = float(all_reduce_sum(dist, loss.detach())) / dist.world_size
            if not math.isfinite(lv):
                raise FloatingPointError(
                    f"training loss is {lv} at step {step}; lower optim.lr or check the dataset targets"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if o.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(core.parameters(), o.grad_clip)
            optimizer.step()
            scheduler.step()
            ema_update(ema, core, min(o.ema_decay, (1 + step) / (10 + step)))
            done = step + 1
            losses.append((done, lv))
            window.append(lv)
            n_window += len(batch.target) * dist.world_size
            if progress is not None:
                progress.update(task, completed=done, loss=f"{lv:.4f}")
            if dist.is_main:
                val = _log_eval_checkpoint(done, window, n_window, t_window, cfg, ema, table, val_rows, device,
                                           scheduler, metrics_csv, rr_log, run_dir, config_yaml)
                if val is not None:
                    val_metrics = val
                if done % cfg.log_every == 0 or done == cfg.steps:
                    t_window, n_window = time.perf_counter(), 0
                if done % cfg.checkpoint_every == 0 or done == end:
                    last_ckpt = save_checkpoint(
                        run_dir, done, model=core, ema=ema, optimizer=optimizer, scheduler=scheduler,
                        config_yaml=config_yaml, keep=cfg.keep_checkpoints,
                    )
            if dist.enabled and (done % cfg.checkpoint_every == 0 or done == end):
                barrier(dist)
    finally:
        if progress is not None:
            progress.stop()
        if rr_log is not None:
            rr_log.close()
    if last_ckpt is None or not dist.is_main:  # resumed a finished run, or rank 0 wrote it (barrier above)
        last_ckpt = latest_checkpoint(run_dir)
    assert last_ckpt is not None
    return TrainResult(
        run_dir=run_dir, step=max(start, end), checkpoint=last_ckpt,
        final_loss=float(np.mean(window[-cfg.log_every:])) if window else math.nan,
        val_metrics=val_metrics, losses=losses, best=best_checkpoint_info(run_dir) if cfg.best_metric else None,
    )
