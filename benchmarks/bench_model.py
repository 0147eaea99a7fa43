"""Throughput and latency of the contact-flow generator on the CPU; prints a markdown table.

    .venv/bin/python benchmarks/bench_model.py                 # default ModelConfig
    .venv/bin/python benchmarks/bench_model.py --preset cpu_small --variants

Training: samples/s of full optimizer steps (augmentation, Eq. 8 loss, backward, AdamW, EMA) on in-memory
batches of K=64 queries, N=1024 points, H=16. Inference: ``Predictor.predict`` latency for K=64, N=1024,
H=16, 10 Euler steps, batch 1, median over repeats (z_t once, cached cross-attention keys/values).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import numpy as np
import torch

from flowkit.model import ContactFlowGenerator, ModelConfig, Normalization, Predictor
from flowkit.train.config import TrainConfig, load_preset
from flowkit.train.data import Batch
from flowkit.train.trainer import augment_batch, ema_update, training_loss

K, N, H = 64, 1024, 16


def _batch(b: int, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    cloud = torch.randn(b, N, 3, generator=g) * torch.tensor([0.02, 0.008, 0.004])
    target = torch.cat([torch.randn(b, K, H, 3, generator=g) * 0.003, torch.rand(b, K, H, 1, generator=g)], -1)
    return Batch(cloud_prev=cloud, cloud_now=cloud + 0.0005, queries=cloud[:, :K].clone(), visibility=torch.ones(b, K),
                 target=target, valid=torch.ones(b, K, H), sample_valid=torch.ones(b))


def bench_train(cfg: TrainConfig, steps: int, batch_size: int) -> float:
    """Samples per second of complete training steps."""
    torch.manual_seed(0)
    model = ContactFlowGenerator(cfg.model, Normalization(mean=(0, 0, 0, 0.3), std=(0.003, 0.003, 0.003, 0.4)))
    ema = copy.deepcopy(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = _batch(batch_size)
    times = []
    for step in range(steps + 2):
        g = torch.Generator().manual_seed(step)
        t0 = time.perf_counter()
        loss = training_loss(model, model, augment_batch(batch, cfg, g), cfg, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        ema_update(ema, model, 0.999)
        if step >= 2:  # warm-up steps excluded
            times.append(time.perf_counter() - t0)
    return batch_size / statistics.median(times)


def bench_infer(mcfg: ModelConfig, repeats: int, steps: int = 10) -> tuple[float, float]:
    """Median and 90th-percentile latency (ms) of one batch-1 prediction."""
    torch.manual_seed(0)
    pred = Predictor(ContactFlowGenerator(mcfg).eval())
    b = _batch(1)
    prev, now, q = b.cloud_prev[0].numpy(), b.cloud_now[0].numpy(), b.queries[0].numpy()
    for _ in range(3):
        pred.predict(prev, now, q, steps=steps, seed=0)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pred.predict(prev, now, q, steps=steps, seed=0)
        ts.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="", help="training preset for the model size (default: ModelConfig())")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--train-steps", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--variants", action="store_true", help="also time smaller widths / fewer cloud tokens")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_preset(args.preset) if args.preset else TrainConfig()
    rows = [("default" if not args.preset else args.preset, cfg)]
    if args.variants:
        m = cfg.model
        rows += [
            ("cloud_tokens=0 (all N, paper)", cfg.replace(model=m.replace(cloud_tokens=0))),
            ("cloud_tokens=128", cfg.replace(model=m.replace(cloud_tokens=128))),
            ("width=96", cfg.replace(model=m.replace(width=96))),
            ("depth=3", cfg.replace(model=m.replace(depth=3))),
        ]
    print(f"torch {torch.__version__}, {args.threads} threads, K={K} N={N} H={H}, 10 Euler steps\n")
    print("| model | params | width | depth | cloud tokens | train samples/s (batch %d) | infer median ms | infer p90 ms |" % args.batch_size)
    print("|---|---|---|---|---|---|---|---|")
    for name, c in rows:
        params = sum(p.numel() for p in ContactFlowGenerator(c.model).parameters())
        sps = bench_train(c, args.train_steps, args.batch_size)
        med, p90 = bench_infer(c.model, args.repeats)
        m = c.model
        print(f"| {name} | {params / 1e6:.2f} M | {m.width} | {m.depth} | {m.cloud_tokens or 'all'} | {sps:.1f} | {med:.1f} | {p90:.1f} |")


if __name__ == "__main__":
    main()
