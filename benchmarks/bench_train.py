"""Does a training preset learn something measurable? Trains it on a synthetic set and prints a markdown
table of the validation metrics next to their trivial baselines, with wall time and load average.

    .venv/bin/python benchmarks/bench_train.py                          # cpu_small, 10 synthetic episodes
    .venv/bin/python benchmarks/bench_train.py --dataset DS --steps 3000  # any flowkit dataset

The synthetic set (``flowkit.train.synthetic``: a rigid ellipsoid grasped at its +x tip and carried in a
random direction) is written once under ``--workdir``. Baselines: zero motion (ADE/FDE), contact
everywhere (F1) and a uniformly random query (grasp-point error, median); see docs/model.md.
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from pathlib import Path

from flowkit.train import load_preset, train
from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset

ROWS: tuple[tuple[str, str, str], ...] = (
    ("ADE (mean of samples), mm", "ade_mm", "zero_ade_mm"),
    ("FDE (mean of samples), mm", "fde_mm", "zero_fde_mm"),
    ("ADE (one sample), mm", "sample_ade_mm", "zero_ade_mm"),
    ("contact F1", "contact_f1", "all_contact_f1"),
    ("grasp-point error median, mm", "grasp_error_median_mm", "random_grasp_error_mm"),
    ("grasp-point error mean, mm", "grasp_error_mm", ""),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu_small", help="training preset or YAML path")
    ap.add_argument("--dataset", default="", help="train on this dataset instead of the synthetic one")
    ap.add_argument("--steps", type=int, default=0, help="override the preset's steps")
    ap.add_argument("--episodes", type=int, default=10, help="synthetic episodes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/flowkit-bench-train", help="synthetic data and the run folder")
    args = ap.parse_args()
    work = Path(args.workdir)
    ds = Path(args.dataset) if args.dataset else work / f"synthetic_{args.episodes}ep"
    if not args.dataset and not ds.exists():
        make_synthetic_dataset(ds, SyntheticConfig(episodes=args.episodes, frames=24, num_points=256, num_queries=32,
                                                   horizon=16, seed=args.seed))
    overrides: dict = {"dataset": str(ds), "output_dir": str(work / "runs"), "name": Path(args.preset).stem,
                       "overwrite": True, "progress": False, "seed": args.seed}
    if args.steps:
        overrides["steps"] = args.steps
    cfg = load_preset(args.preset, **overrides)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    res = train(cfg)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    with (res.run_dir / "metrics.csv").open() as f:
        sps = [float(r["samples_per_s"]) for r in csv.DictReader(f) if r["samples_per_s"]]
    m = res.val_metrics
    print(f"preset {cfg.name}, dataset {ds}, {res.step} steps x batch {cfg.batch_size}, torch threads "
          f"{cfg.num_threads or 'default'}: {wall / 60:.1f} min wall, {sorted(sps)[len(sps) // 2]:.1f} samples/s "
          f"median over logging windows; load average {load0[0]:.1f} before, {load1[0]:.1f} after\n")
    print("| validation metric | model (EMA) | baseline |")
    print("|---|---|---|")
    for label, key, base in ROWS:
        if key in m:
            b = f"{m[base]:.3g}" if base and base in m else "-"
            print(f"| {label} | {m[key]:.3g} | {b} |")


if __name__ == "__main__":
    main()
