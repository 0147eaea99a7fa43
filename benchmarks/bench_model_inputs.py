"""Which query-state input works, and does the model use P_{t-1}? Short CPU runs on a sparse synthetic dataset.

The dataset is :mod:`flowkit.train.synthetic`'s rigid object (grasped, then translated at 0.8-1.5 mm a frame
in a random direction per episode, so the direction is only observable from P_{t-1} -> P_t), written
through the dataset writer with what extraction gives on a needle:

- sparse clouds (``--cloud``, see :func:`sparse_episode`), padded cyclically to N like the ``pointclouds``
  stage;
- queries within ``--hide-mm`` of the grasp point lose their track 4 frames into the grasp (the jaw hides them):
  their displacement is unknown, their contact is held by Eq. (4) and kept as a target;
- ``--unseen`` queries per episode are not seen before frame T/3 (``query_known`` 0 there).

Each variant trains ``--steps`` steps (same seed, data, split) and is evaluated on the held-out episodes:
``ade_mm`` over valid displacements, contact MAE over valid contact targets of hidden (held) queries and of
visible ones, and ``ade_mm`` again with P_{t-1} replaced by P_t (the ablation: the error grows iff the
model uses P_{t-1}).

    PYTHONPATH=. python benchmarks/bench_model_inputs.py --out /tmp/bench_inputs --steps 1000 [--cloud random]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from flowkit.dataset import keys
from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import EpisodeArrays
from flowkit.dataset.writer import write_dataset
from flowkit.etl.stages.contact import ContactFilteredConfig
from flowkit.etl.stages.pointclouds import resample_exact
from flowkit.sim.truth_dataset import filtered_contact
from flowkit.train.synthetic import SyntheticConfig, synthetic_episode, tiny_model_config

# The synthetic object is 4 cm long and has 16 queries (~1 cm apart): a wider plateau than the default
# 5 mm so that the queries around the grasp point get contact.
CONTACT = ContactFilteredConfig(d_prox_mm=8.0, lambda_mm=4.0)
VARIANTS = {
    "old": dict(query_state="none", motion_cue="nearest"),  # the behaviour before these fields
    "none_aligned": dict(query_state="none", motion_cue="aligned"),
    "flag_aligned": dict(query_state="flag", motion_cue="aligned"),
    "mask_aligned": dict(query_state="mask", motion_cue="aligned"),
    "flag_mask_aligned": dict(query_state="flag_mask", motion_cue="aligned"),  # the defaults
}


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) with b ~ a @ R.T + t (least squares)."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, cb - ca @ R.T


def sparse_episode(
    cfg: SyntheticConfig, e: int, *, n_points: int, hide_mm: float, unseen: int, cloud: str = "consistent"
) -> EpisodeArrays:
    """One synthetic episode as the writer's arrays, with sparse clouds, hidden and late queries.

    ``cloud``: ``random``: 30-45 points drawn afresh on the whole surface every frame (independent
    subsets: no per-point correspondence survives); ``consistent``: one fixed surface sample moved with
    the object, its upper half (as a camera above sees it) with 10 % of the points dropped at random and
    0.1 mm jitter per frame (what voxelised masked depth gives).
    """
    rng = np.random.default_rng([cfg.seed, e, 7])
    frames = synthetic_episode(cfg, e)
    T, K = len(frames), cfg.num_queries
    q = np.stack([f[keys.QUERIES] for f in frames]).astype(np.float64)
    jaw = np.stack([f[keys.jaw_midpoint(0)] for f in frames]).astype(np.float64)[:, None]
    closed = np.stack([f[keys.jaw_closed(0)] for f in frames]).astype(bool)
    coverage = np.ones((T, K), bool)
    near = np.linalg.norm(q - jaw, axis=-1) < hide_mm * 1e-3
    closed_for = np.cumsum(closed[:, 0]) * closed[:, 0]  # frames the jaw has been closed
    coverage &= ~(near & (closed_for > 3)[:, None])  # hidden once the jaw has closed on them
    late = rng.choice(K, size=unseen, replace=False)
    coverage[: T // 3, late] = False
    vis = coverage & (rng.uniform(size=(T, K)) > 0.1)
    contact = filtered_contact(q, vis, jaw, closed, CONTACT)
    points = np.empty((T, n_points, 3), np.float32)
    count = np.zeros(T, np.int64)
    surface = frames[0][keys.POINTCLOUD].astype(np.float64)
    surface = surface[surface[:, 2] >= np.median(surface[:, 2])]  # the half a camera above sees
    for t in range(T):
        if cloud == "random":
            real = frames[t][keys.POINTCLOUD][: rng.integers(30, 46)].astype(np.float64)
        else:
            R, u = _kabsch(q[0], q[t])
            keep = rng.uniform(size=len(surface)) > 0.1
            real = surface[keep] @ R.T + u + rng.normal(scale=1e-4, size=(int(keep.sum()), 3))
        points[t], count[t] = resample_exact(real, n_points)
    black = np.zeros((16, 16, 3), np.uint8)
    return EpisodeArrays(
        name=f"ep{e:03d}", task="synthetic pickup", fps=float(cfg.fps), horizon=cfg.horizon,
        frames=[(black, black)] * T, points_obj_m=points, count=count,
        queries_smooth_m=np.where(coverage[..., None], q, np.nan).astype(np.float32), coverage=coverage,
        visibility=vis, contact=contact.astype(np.float32), jaw_midpoint_obj_m=jaw.astype(np.float32),
        jaw_closed=closed[:, None] if closed.ndim == 1 else closed, origin_world_m=np.zeros(3),
    )


def cue_error(table) -> dict[str, float]:
    """|mean motion cue over real points - true object motion t-1 -> t|, mm, moving and static frames."""
    from flowkit.model.encoder import cloud_motion

    rows = np.flatnonzero(table.prev_row != np.arange(len(table)))
    b = table.batch(rows)
    prev = table.prev_row[rows]
    v, ok = table.target[prev][:, :, 0, :3], table.valid[prev][:, :, 0] > 0
    v_true = (v * ok[..., None]).sum(1) / np.maximum(ok.sum(1, keepdims=True), 1)
    has, moving = ok.any(1), np.linalg.norm(v_true, axis=1) > 2e-4
    out = {"true_motion_mm": float(np.linalg.norm(v_true[has & moving], axis=1).mean() * 1e3)}
    for name, kw in (("nearest", {}), ("aligned", dict(real_prev=b.real_prev, real_now=b.real_now, align=True))):
        cue = cloud_motion(b.cloud_prev, b.cloud_now, **kw)
        w = b.real_prev.float()[..., None]
        err = np.linalg.norm(((cue * w).sum(1) / w.sum(1)).numpy() - v_true, axis=1) * 1e3
        out[f"{name}_moving_mm"] = float(err[has & moving].mean())
        out[f"{name}_static_mm"] = float(err[has & ~moving].mean())
    return out


@torch.no_grad()
def evaluate(model, table, rows, *, same_prev: bool, samples: int = 2) -> dict[str, float]:
    """ade_mm (valid displacements), contact MAE of hidden-held and of visible queries (valid contact)."""
    model.eval()
    g = torch.Generator().manual_seed(123)
    err, cw, ch, cv = [], [], [], []
    for i in range(0, len(rows), 64):
        b = table.batch(rows[i : i + 64])
        if same_prev:
            b = b.replace(cloud_prev=b.cloud_now, real_prev=b.real_now)
        cond = model.encode(b.cloud_prev, b.cloud_now, b.queries, **b.model_inputs())
        fs, cs = [], []
        for _ in range(samples):
            f, c = model.integrate(cond, torch.randn(b.target.shape, generator=g))
            fs.append(f)
            cs.append(c)
        f, c = torch.stack(fs).mean(0), torch.stack(cs).mean(0)
        d = (f - b.target[..., :3]).norm(dim=-1) * 1e3
        err.append((d * b.valid).sum().item())
        cw.append(b.valid.sum().item())
        ce = (c - b.target[..., 3]).abs() * b.contact_valid
        held = ((b.visibility == 0) & (b.query_known > 0)).float()[..., None]
        ch.append(((ce * held).sum().item(), (b.contact_valid * held).sum().item()))
        cv.append(((ce * (1 - held)).sum().item(), (b.contact_valid * (1 - held)).sum().item()))
    return {
        "ade_mm": sum(err) / max(sum(cw), 1),
        "contact_mae_held": sum(a for a, _ in ch) / max(sum(n for _, n in ch), 1),
        "contact_mae_visible": sum(a for a, _ in cv) / max(sum(n for _, n in cv), 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--points", type=int, default=128)
    ap.add_argument("--hide-mm", type=float, default=12.0)
    ap.add_argument("--unseen", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cloud", choices=("consistent", "random"), default="consistent")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from flowkit.model.checkpoint import load_generator
    from flowkit.train import AugmentConfig, DataConfig, OptimConfig, TrainConfig, train
    from flowkit.train.data import load_frame_table, split_episodes

    cfg = SyntheticConfig(episodes=args.episodes, frames=24, num_points=args.points, num_queries=16, horizon=4)
    ds = args.out / "ds"
    if not (ds / "meta" / "info.json").is_file():
        eps = [sparse_episode(cfg, e, n_points=args.points, hide_mm=args.hide_mm, unseen=args.unseen,
                              cloud=args.cloud) for e in range(args.episodes)]
        write_dataset(ds, "flowkit/bench_inputs", eps, DatasetWriterConfig(parallel_encoding=False))
    table = load_frame_table(ds)
    split = split_episodes(table, 0.25, args.seed)
    v, d = table.valid[split.val_rows], np.linalg.norm(table.target[split.val_rows][..., :3], axis=-1) * 1e3
    results = {"motion_cue": cue_error(table), "zero_motion_ade_mm": float((d * v).sum() / v.sum())}
    print(json.dumps(results), flush=True)
    for name in args.variants.split(","):
        model_cfg = tiny_model_config(horizon=4, motion_scale_m=0.001, **VARIANTS[name])
        tc = TrainConfig(
            dataset=str(ds), name=name,
            output_dir=str(args.out / "runs"), model=model_cfg, steps=args.steps, batch_size=16,
            eval_every=args.steps, checkpoint_every=args.steps, log_every=50, progress=False, num_threads=1,
            optim=OptimConfig(lr=1e-3, warmup_steps=20), data=DataConfig(val_fraction=0.25),
            augment=AugmentConfig(rotation="none", num_patches=8), eval_samples=1, seed=args.seed, overwrite=True,
        )
        t0 = time.perf_counter()
        res = train(tc)
        model = load_generator(res.checkpoint)
        out = evaluate(model, table, split.val_rows, same_prev=False)
        out["ade_mm_prev_replaced_by_now"] = evaluate(model, table, split.val_rows, same_prev=True)["ade_mm"]
        out["train_s"] = time.perf_counter() - t0
        results[name] = out
        print(json.dumps({name: out}), flush=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
