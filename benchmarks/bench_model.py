"""Throughput and latency of the contact-flow generator; prints a markdown table and the load average.

    .venv/bin/python benchmarks/bench_model.py                 # default ModelConfig, CPU, 2 threads
    .venv/bin/python benchmarks/bench_model.py --preset cpu_small --variants
    .venv/bin/python benchmarks/bench_model.py --device cuda   # on a GPU machine

Training: samples/s of full optimizer steps (augmentation, Eq. 8 loss, backward, AdamW, EMA) on in-memory
batches (default K=64 queries, N=1024 points, H=16; ``--train-points/--train-queries`` for other sizes),
median and spread over steps. Inference: ``Predictor.predict`` latency for K=64, N=1024, H=16, 10 Euler
steps, batch 1 (z_t, the cross-attention keys/values and the adaLN modulations once per call), median and
spread over ``--rounds`` rounds of ``--repeats`` calls. The machine's load average is printed before and
after, since other processes sharing the cores inflate every figure.
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import numpy as np
import torch

from flowkit.model import ContactFlowGenerator, ModelConfig, Normalization, Predictor
from flowkit.train.config import TrainConfig, load_preset
from flowkit.train.data import Batch
from flowkit.train.trainer import augment_batch, ema_update, training_loss

K, N, H = 64, 1024, 16


def _batch(b: int, seed: int = 0, n: int = N, k: int = K) -> Batch:
    g = torch.Generator().manual_seed(seed)
    cloud = torch.randn(b, n, 3, generator=g) * torch.tensor([0.02, 0.008, 0.004])
    target = torch.cat([torch.randn(b, k, H, 3, generator=g) * 0.003, torch.rand(b, k, H, 1, generator=g)], -1)
    return Batch(cloud_prev=cloud, cloud_now=cloud + 0.0005, queries=cloud[:, :k].clone(), visibility=torch.ones(b, k),
                 target=target, valid=torch.ones(b, k, H), sample_valid=torch.ones(b))


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def bench_train(cfg: TrainConfig, steps: int, batch_size: int, *, n: int = N, k: int = K,
                device: str = "cpu") -> tuple[float, float, float]:
    """Samples per second of complete training steps: (median, slowest-decile, fastest-decile) over steps."""
    torch.manual_seed(0)
    model = ContactFlowGenerator(cfg.model, Normalization(mean=(0, 0, 0, 0.3), std=(0.003, 0.003, 0.003, 0.4)))
    model = model.to(device)
    ema = copy.deepcopy(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = _batch(batch_size, n=n, k=k)
    times = []
    for step in range(steps + 2):
        g = torch.Generator().manual_seed(step)
        t0 = time.perf_counter()
        loss = training_loss(model, model, augment_batch(batch, cfg, g).to(device), cfg, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        ema_update(ema, model, 0.999)
        _sync(device)
        if step >= 2:  # warm-up steps excluded
            times.append(time.perf_counter() - t0)
    sps = batch_size / np.asarray(times)
    return float(np.median(sps)), float(np.percentile(sps, 10)), float(np.percentile(sps, 90))


def bench_infer(mcfg: ModelConfig, repeats: int, rounds: int = 1, steps: int = 10,
                device: str = "cpu") -> dict[str, float]:
    """Latency (ms) of one batch-1 prediction: median, p10/p90 over all calls, and the spread of the
    per-round medians (min, max) over ``rounds`` rounds of ``repeats`` calls."""
    torch.manual_seed(0)
    pred = Predictor(ContactFlowGenerator(mcfg).eval(), device)
    b = _batch(1)
    prev, now, q = b.cloud_prev[0].numpy(), b.cloud_now[0].numpy(), b.queries[0].numpy()
    for _ in range(3):
        pred.predict(prev, now, q, steps=steps, seed=0)
    ts, medians = [], []
    for _ in range(rounds):
        rt = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pred.predict(prev, now, q, steps=steps, seed=0)  # returns numpy: includes the device sync
            rt.append((time.perf_counter() - t0) * 1000)
        ts += rt
        medians.append(float(np.median(rt)))
    return {"median": float(np.median(ts)), "p10": float(np.percentile(ts, 10)), "p90": float(np.percentile(ts, 90)),
            "round_min": min(medians), "round_max": max(medians)}


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} (1/5/15 min)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="", help="training preset for the model size (default: ModelConfig())")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--repeats", type=int, default=30, help="predictions per round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of --repeats predictions (spread of the medians)")
    ap.add_argument("--train-steps", type=int, default=6, help="timed optimizer steps (0 skips training)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--train-points", type=int, default=N, help="N of the training batches")
    ap.add_argument("--train-queries", type=int, default=K, help="K of the training batches")
    ap.add_argument("--variants", action="store_true", help="also time fewer cloud tokens / smaller widths")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = args.device
    cfg = load_preset(args.preset) if args.preset else TrainConfig()
    rows = [("default" if not args.preset else args.preset, cfg)]
    if args.variants:
        m = cfg.model
        rows += [
            ("cloud_tokens=0 (all N, paper)", cfg.replace(model=m.replace(cloud_tokens=0))),
            ("cloud_tokens=64", cfg.replace(model=m.replace(cloud_tokens=64))),
            ("width=96", cfg.replace(model=m.replace(width=96))),
            ("depth=3", cfg.replace(model=m.replace(depth=3))),
        ]
    dev = torch.cuda.get_device_name(device) if device.startswith("cuda") else f"CPU, {args.threads} threads"
    print(f"torch {torch.__version__}, {dev}; inference K={K} N={N} H={H}, 10 Euler steps, batch 1; "
          f"training batch {args.batch_size} x K={args.train_queries} N={args.train_points}")
    print(f"before: {_load()}\n")
    print("| model | params | width | depth | cloud tokens | train samples/s median [p10, p90] "
          "| infer ms median [p10, p90] | infer round medians min-max |")
    print("|---|---|---|---|---|---|---|---|")
    for name, c in rows:
        params = sum(p.numel() for p in ContactFlowGenerator(c.model).parameters())
        train_s = "-"
        if args.train_steps > 0:
            sps, lo, hi = bench_train(c, args.train_steps, args.batch_size, n=args.train_points,
                                      k=args.train_queries, device=device)
            train_s = f"{sps:.1f} [{lo:.1f}, {hi:.1f}]"
        r = bench_infer(c.model, args.repeats, args.rounds, device=device)
        m = c.model
        print(f"| {name} | {params / 1e6:.2f} M | {m.width} | {m.depth} | {m.cloud_tokens or 'all'} | {train_s} "
              f"| {r['median']:.1f} [{r['p10']:.1f}, {r['p90']:.1f}] | {r['round_min']:.1f}-{r['round_max']:.1f} |")
    print(f"\nafter: {_load()}")


if __name__ == "__main__":
    main()
