"""Extraction accuracy against the simulator's ground truth (gt/), and throughput per stage.

Run:
    .venv/bin/python benchmarks/bench_extraction.py --episodes 20 --resolution 640x480 [--tasks ...]
    .venv/bin/python benchmarks/bench_extraction.py --videos DIR [--episodes N] [--work DIR] [--set k=v ...]

Without ``--videos`` it records ``--episodes`` scripted demonstrations per task (seeds 0..N-1) under
``<work>/videos/<task>``; with ``--videos DIR`` it reuses ``DIR/<task>/<episode>/`` recordings (the first
``--episodes`` of each task, sorted by name). It runs ``flowkit extract`` (stage cache in
``<work>/cache/<task>``, so a second run with the same code and config only evaluates; ``--from STAGE``
recomputes from a stage) and prints one markdown row per task. Metrics, per task, pooled over episodes:

- **track error** (median / p90, mm): each extracted query is attached at its first covered frame ``t0``
  to its k=4 nearest ground-truth surface points (inverse-distance weights); its true displacement at
  ``t`` is their weighted displacement since ``t0``. The error is ``|(q_t - q_t0) - true displacement|``
  of the smoothed queries (``splines.queries_smooth_m``, world frame), over covered samples only.
  It measures flow (the training target), not the absolute frame-0 offset, which mixes in the
  ground-truth surface sampling (reported separately as "frame-0 offset").
- **lost**: fraction of queries not covered by the spline at the last frame.
- **contact P / R / F1**: ``c > 0.5`` against the ground-truth contact of the query, pooled over covered
  (t, query) samples. The simulator marks its surface points within ``CONTACT_RADIUS_M`` (6 mm) of a
  closed, holding jaw's grasp centre, plus the grasp's anchored nodes. A query is in contact when its
  nearest surface point is, *or* when a jaw holds the object and the query's true position (the same
  k=4 interpolation as the track error) lies within 6 mm of that jaw's true grasp centre
  (``gt/jaw_points_world_m``: halfway between base and tips' midpoint). The second clause applies the
  simulator's own rule to the query itself: a soft flap's surface points are its ~7 mm-spaced FEM nodes
  (single_reveal: 121 nodes, at most 2 marked per frame), so "nearest node" alone marks almost no query
  and made contact F1 meaningless there; on the dense needle points the two clauses nearly coincide.
- **jaw acc**: fraction of (t, tool) samples where ``tools.jaw_closed`` equals gt ``jaw_closed``.
- **grasp err** (median, mm): for each tool with a ground-truth grasp point (``outcome.json``), at its
  first ground-truth contact onset ``t_on`` the query whose extracted contact rises most within
  ``[t_on, t_on + 15)`` (rise over its value at ``t_on - 1``, so that a region already held by the other
  tool in bimanual tasks is not picked again), at its position at ``t_on`` (or its nearest covered
  frame), vs. the true grasp point. A tool whose contact never rises there counts as a miss (inf; the
  median then ignores it only while misses are fewer than half). Note the floor from the query spacing
  (64 farthest-point samples over the object).
- **extract frames/s**: stereo frames of the task divided by the wall time of its ``flowkit extract``
  call (every stage computed unless cached), this machine; per-stage seconds printed below the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

GRASP_WINDOW = 15  # frames after the ground-truth contact onset in which the grasped query must light up
CONTACT_RADIUS_M = 0.006  # the simulator's GraspConfig.contact_radius_m


def evaluate_episode(rec_dir: Path, cache_dir: Path) -> dict:
    """Metrics of one extracted episode (``cache_dir`` is the stage cache root) against ``rec_dir/gt``."""
    ep = rec_dir.name
    c = cache_dir / "episodes" / ep
    ld = lambda s, a: np.load(c / s / f"{a}.npy")  # noqa: E731
    q = ld("splines", "queries_smooth_m")  # (T, K, 3) object frame
    cov = ld("splines", "coverage")
    origin = ld("lift3d", "origin_world_m")
    contact = ld("contact", "contact")
    jaw_closed = ld("tools", "jaw_closed")
    gt_tracks = np.load(rec_dir / "gt/tracks_world_m.npy")
    gt_contact = np.load(rec_dir / "gt/contact.npy")  # (T, M, A)
    gt_jaw = np.load(rec_dir / "gt/jaw_closed.npy")
    outcome = json.loads((rec_dir / "gt/outcome.json").read_text())
    gt_jaw_pts = np.load(rec_dir / "gt/jaw_points_world_m.npy").astype(np.float64)  # (T, A, 3, 3)
    gt_center = 0.5 * (gt_jaw_pts[:, :, 2] + 0.5 * (gt_jaw_pts[:, :, 0] + gt_jaw_pts[:, :, 1]))  # (T, A, 3)
    holding = gt_contact.any(axis=1)  # (T, A)
    qw = q + origin
    out: dict = {"episode": ep}
    first = np.argmax(cov, axis=0)  # first covered frame per query
    has = cov.any(axis=0)
    flow_err, abs_off, lost = [], [], 1.0 - float(cov[-1].mean())
    tp = fp = fn = 0
    for k in np.flatnonzero(has):
        t0 = first[k]
        d, idx = cKDTree(gt_tracks[t0]).query(qw[t0, k], k=4)
        w = 1.0 / np.maximum(d, 1e-4)
        w /= w.sum()
        abs_off.append(d[0])
        disp_gt = (gt_tracks[:, idx] * w[None, :, None]).sum(1) - (gt_tracks[t0, idx] * w[:, None]).sum(0)
        disp_est = qw[:, k] - qw[t0, k]
        m = cov[:, k]
        flow_err.extend(np.linalg.norm(disp_est[m] - disp_gt[m], axis=-1))
        pos_gt = (gt_tracks[:, idx] * w[None, :, None]).sum(1)  # (T, 3) the query's true position
        near = np.linalg.norm(pos_gt[:, None] - gt_center[:, : holding.shape[1]], axis=-1) <= CONTACT_RADIUS_M
        gtc = gt_contact[:, idx[0]].any(-1) | (near & holding).any(-1)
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
    out["grasp_err_mm"] = grasp_errors(qw, cov, contact, gt_contact, outcome)
    return out


def grasp_errors(qw: np.ndarray, cov: np.ndarray, contact: np.ndarray, gt_contact: np.ndarray, outcome: dict) -> list[float]:
    """Grasp-point error per tool with a true grasp point, mm (see the module docstring); inf = miss."""
    errs = []
    points = outcome.get("grasp_point_world_m", {}) or {}
    for a, arm in enumerate(points):
        gp = points[arm]
        if gp is None or a >= gt_contact.shape[2]:
            continue
        onset = np.flatnonzero(gt_contact[:, :, a].any(1))
        if onset.size == 0:
            continue
        t_on = int(onset[0])
        window = contact[t_on:t_on + GRASP_WINDOW]
        before = contact[t_on - 1] if t_on > 0 else np.zeros(contact.shape[1])
        rise = np.nanmax(window, axis=0) - before if window.size else np.zeros(0)
        if rise.size == 0 or not np.isfinite(rise).any() or np.nanmax(rise) <= 0:
            errs.append(float("inf"))
            continue
        k = int(np.nanargmax(rise))
        covered = np.flatnonzero(cov[:, k])
        t = t_on if cov[t_on, k] else int(covered[np.argmin(np.abs(covered - t_on))])
        errs.append(1000 * float(np.linalg.norm(qw[t, k] - np.asarray(gp))))
    return errs


def episode_dirs(folder: Path, limit: int | None) -> list[Path]:
    """The recordings (sub-folders with gt/) of one task folder, sorted, at most ``limit``."""
    eps = sorted(p for p in folder.iterdir() if (p / "gt").is_dir())
    return eps[:limit] if limit else eps


def summarize(task: str, res: list[dict], n_total: int, fps: float) -> str:
    """One markdown table row."""
    cat = lambda key: np.concatenate([r[key] for r in res]) if res else np.array([np.nan])  # noqa: E731
    fe, off = cat("flow_err_mm"), cat("frame0_offset_mm")
    if fe.size == 0:
        fe = np.array([np.nan])
    tp, fp, fn = (sum(r[k] for r in res) for k in ("tp", "fp", "fn"))
    P = tp / (tp + fp) if tp + fp else float("nan")
    R = tp / (tp + fn) if tp + fn else float("nan")
    F = 2 * P * R / (P + R) if P + R else (0.0 if tp + fp + fn else float("nan"))
    ge = np.array([g for r in res for g in r["grasp_err_mm"]])
    misses = int(np.isinf(ge).sum())
    ge_med = float(np.median(ge)) if ge.size else float("nan")
    lost = np.mean([r["lost"] for r in res]) if res else float("nan")
    jaw = np.mean([r["jaw_acc"] for r in res]) if res else float("nan")
    return (
        f"| {task} | {len(res)}/{n_total} | {np.median(fe):.2f} / {np.percentile(fe, 90):.2f} | {np.median(off):.2f} | "
        f"{lost:.2f} | {P:.2f} / {R:.2f} / {F:.2f} | {jaw:.3f} | {ge_med:.2f} ({ge.size - misses}/{ge.size}) | "
        f"{fps:.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="episodes per task (recorded, or the first N reused)")
    ap.add_argument("--tasks", nargs="+", default=["needle_pickup", "single_reveal", "bimanual_reveal", "needle_handover"])
    ap.add_argument("--robot", default="dvrk")
    ap.add_argument("--resolution", default="640x480", help="WIDTHxHEIGHT of recordings made here")
    ap.add_argument("--videos", type=Path, default=None, help="reuse DIR/<task>/<episode>/ recordings")
    ap.add_argument("--work", type=Path, default=None, help="recordings (without --videos) and stage caches")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="pipeline override stage.field=value")
    ap.add_argument("--from", dest="from_stage", default=None, help="recompute from this stage on")
    ap.add_argument("--workers", type=int, default=1, help="episodes extracted in parallel")
    args = ap.parse_args()
    from flowkit.etl.runner import ExtractOptions, extract

    if args.videos is not None and not args.videos.is_dir():
        sys.exit(f"--videos {args.videos}: no such folder (expected DIR/<task>/<episode>/ recordings)")
    w, h = (int(v) for v in args.resolution.split("x"))
    work = args.work or Path(tempfile.mkdtemp(prefix="flowkit-bench-extract-"))
    print(f"work folder: {work}")
    rows, stage_lines = [], []
    for task in args.tasks:
        if args.videos is not None:
            videos = args.videos / task
            if not videos.is_dir():
                print(f"skip {task}: {videos} does not exist", file=sys.stderr)
                continue
        else:
            from flowkit.sim.record import RecordConfig, record

            videos = work / "videos" / task
            record(RecordConfig(task=task, robot=args.robot, episodes=args.episodes, out=videos, seed=0,
                                resolution=(w, h)))
        eps = episode_dirs(videos, args.episodes)
        if not eps:
            print(f"skip {task}: no recordings with gt/ in {videos}", file=sys.stderr)
            continue
        # Extract exactly the chosen episodes: link them into one folder per task.
        chosen = work / "chosen" / task
        chosen.mkdir(parents=True, exist_ok=True)
        for p in chosen.iterdir():
            if p.is_symlink():
                p.unlink()
        for e in eps:
            (chosen / e.name).symlink_to(e.resolve(), target_is_directory=True)
        t = time.perf_counter()
        rep = extract(ExtractOptions(input=chosen, out=work / "ds" / task, cache=work / "cache" / task,
                                     write_dataset=False, overrides=tuple(args.overrides),
                                     from_stage=args.from_stage, workers=args.workers))
        wall = time.perf_counter() - t
        frames = sum(e.num_frames for e in rep.episodes)
        stage_s: dict = {}
        for e in rep.episodes:
            for s in e.stages:
                stage_s[s.stage] = stage_s.get(s.stage, 0.0) + s.seconds
        res = [evaluate_episode(chosen / e.episode, rep.cache_dir) for e in rep.episodes if e.ok]
        rows.append(summarize(task, res, len(rep.episodes), frames / wall))
        stage_lines.append(f"- {task}: " + ", ".join(f"{k} {v:.1f}" for k, v in stage_s.items())
                           + f" s ({frames} frames, wall {wall:.1f} s)")
    print()
    print("| task | episodes | track err median / p90 (mm) | frame-0 offset median (mm) | lost | "
          "contact P / R / F1 | jaw acc | grasp err median (mm) (hits/tools) | extract frames/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    print()
    print("Stage seconds (summed over episodes):")
    for s in stage_lines:
        print(s)


if __name__ == "__main__":
    main()
