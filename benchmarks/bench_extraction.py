"""Extraction accuracy against the simulator's ground truth, and throughput per stage.

Run: .venv/bin/python benchmarks/bench_extraction.py --episodes 20 --resolution 640x480 [--tasks ...]
Records demonstrations (or reuses --videos), runs `flowkit extract`, and compares with gt/:

- track error: smoothed query positions vs. ground truth. Each query is attached at frame 0 to its k=4
  nearest ground-truth surface points (inverse-distance weights); its true position at t is its frame-0
  estimate moved by their weighted displacement. "flow error" is |(q_t - q_0) - true displacement|;
  "frame-0 offset" is the distance from q_0 to the nearest ground-truth surface point (includes the
  ground-truth sampling spacing). Only covered (t, k) samples count; "lost" is the fraction of queries
  not covered at the last frame.
- contact: (c > 0.5) vs. the ground-truth contact of the query's nearest surface point (any tool),
  over covered samples: precision, recall, F1; jaw-closure accuracy of g_t vs. gt jaw_closed.
- grasp-point error: at each tool's first ground-truth contact onset, the query with the highest
  extracted contact in the next 15 frames, at the onset, vs. the true grasp point (outcome.json).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree


def evaluate_episode(rec_dir: Path, cache_dir: Path) -> dict:
    ep = rec_dir.name
    c = cache_dir / "episodes" / ep
    ld = lambda s, a: np.load(c / s / f"{a}.npy")  # noqa: E731
    q = ld("splines", "queries_smooth_m")  # (T,K,3) object frame
    cov = ld("splines", "coverage")
    origin = ld("lift3d", "origin_world_m")
    contact = ld("contact", "contact")
    jaw_closed = ld("tools", "jaw_closed")
    gt_tracks = np.load(rec_dir / "gt/tracks_world_m.npy")
    gt_contact = np.load(rec_dir / "gt/contact.npy")  # (T,M,A)
    gt_jaw = np.load(rec_dir / "gt/jaw_closed.npy")
    outcome = json.loads((rec_dir / "gt/outcome.json").read_text())
    T, K, _ = q.shape
    qw = q + origin
    out: dict = {"episode": ep}
    first = np.argmax(cov, axis=0)  # first covered frame per query
    has = cov.any(axis=0)
    tree0 = cKDTree(gt_tracks[0])
    flow_err, abs_off, lost = [], [], 1.0 - float(cov[-1].mean())
    tp = fp = fn = 0
    for k in np.flatnonzero(has):
        t0 = first[k]
        tree = cKDTree(gt_tracks[t0])
        d, idx = tree.query(qw[t0, k], k=4)
        w = 1.0 / np.maximum(d, 1e-4)
        w /= w.sum()
        abs_off.append(d[0])
        disp_gt = (gt_tracks[:, idx] * w[None, :, None]).sum(1) - (gt_tracks[t0, idx] * w[:, None]).sum(0)
        disp_est = qw[:, k] - qw[t0, k]
        m = cov[:, k]
        flow_err.extend(np.linalg.norm(disp_est[m] - disp_gt[m], axis=-1))
        gtc = gt_contact[:, idx[0]].any(-1)
        pred = contact[:, k] > 0.5
        tp += int((pred & gtc & m).sum())
        fp += int((pred & ~gtc & m).sum())
        fn += int((~pred & gtc & m).sum())
    out["flow_err_mm"] = 1000 * np.asarray(flow_err)
    out["frame0_offset_mm"] = 1000 * np.asarray(abs_off)
    out["lost"] = lost
    out["tp"], out["fp"], out["fn"] = tp, fp, fn
    n = min(jaw_closed.shape[1], gt_jaw.shape[1])
    out["jaw_acc"] = float((jaw_closed[:, :n] == gt_jaw[:, :n]).mean())
    grasp_err = []
    arms = list(outcome.get("grasp_point_world_m", {}).keys())
    for a, arm in enumerate(arms):
        gp = outcome["grasp_point_world_m"][arm]
        if gp is None or a >= gt_contact.shape[2]:
            continue
        onset = np.flatnonzero(gt_contact[:, :, a].any(1))
        if onset.size == 0:
            continue
        t_on = int(onset[0])
        window = contact[t_on:t_on + 15]
        if not np.isfinite(window).any() or window.max() <= 0:
            grasp_err.append(np.inf)
            continue
        k = int(np.unravel_index(np.nanargmax(window), window.shape)[1])
        pos = qw[t_on, k] if np.isfinite(qw[t_on, k]).all() else qw[np.flatnonzero(cov[:, k])[0], k]
        grasp_err.append(1000 * float(np.linalg.norm(pos - np.asarray(gp))))
    out["grasp_err_mm"] = grasp_err
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--tasks", nargs="+", default=["needle_pickup", "single_reveal", "bimanual_reveal", "needle_handover"])
    ap.add_argument("--robot", default="dvrk")
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--videos", type=Path, default=None, help="reuse recordings instead of recording")
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.sim.record import RecordConfig, record

    w, h = (int(v) for v in args.resolution.split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="flowkit-bench-extract-"))
    print(f"| task | episodes | track flow err median / p90 (mm) | frame-0 offset median (mm) | lost | "
          f"contact P / R / F1 | jaw acc | grasp err median (mm) | extract frames/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task in args.tasks:
        videos = args.videos / task if args.videos else work / "videos" / task
        if not args.videos:
            record(RecordConfig(task=task, robot=args.robot, episodes=args.episodes, out=videos, seed=0,
                                resolution=(w, h)))
        t = time.perf_counter()
        rep = extract(ExtractOptions(input=videos, out=work / "ds" / task, write_dataset=False))
        wall = time.perf_counter() - t
        frames = sum(e.num_frames for e in rep.episodes)
        stage_s: dict = {}
        for e in rep.episodes:
            for s in e.stages:
                stage_s[s.stage] = stage_s.get(s.stage, 0.0) + s.seconds
        res = [evaluate_episode(videos / e.episode, rep.cache_dir) for e in rep.episodes if e.ok]
        fe = np.concatenate([r["flow_err_mm"] for r in res]) if res else np.array([np.nan])
        off = np.concatenate([r["frame0_offset_mm"] for r in res]) if res else np.array([np.nan])
        tp, fp, fn = (sum(r[k] for r in res) for k in ("tp", "fp", "fn"))
        P = tp / (tp + fp) if tp + fp else float("nan")
        R = tp / (tp + fn) if tp + fn else float("nan")
        F = 2 * P * R / (P + R) if P + R else float("nan")
        ge = np.array([g for r in res for g in r["grasp_err_mm"]]) if res else np.array([])
        print(f"| {task} | {len(res)}/{len(rep.episodes)} | {np.median(fe):.2f} / {np.percentile(fe, 90):.2f} | "
              f"{np.median(off):.2f} | {np.mean([r['lost'] for r in res]):.2f} | {P:.2f} / {R:.2f} / {F:.2f} | "
              f"{np.mean([r['jaw_acc'] for r in res]):.3f} | {np.median(ge) if ge.size else float('nan'):.2f} | "
              f"{frames / wall:.1f} |")
        print("  stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in stage_s.items()) + f" (frames {frames})")


if __name__ == "__main__":
    main()
