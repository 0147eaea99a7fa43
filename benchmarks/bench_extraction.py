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
- **contact, two grades** (``flowkit.sim.grading``; docs/extraction.md, "Grading contact"), pooled over
  covered (t, query) samples. Each extracted query gets its true trajectory (attached at its first covered
  frame to its k=4 nearest true surface points) and true visibility.
  *Perception grade*: the extracted contact against Eqs. (3)-(4) with the same parameters on the true inputs
  (true closure, true jaw midpoint, true query positions and visibility): mean |c - c_true| and P / R / F1
  of ``c > 0.5``. *Engagement grade*: against physical holding (a jaw holds the object and, needles, the
  query is within 3 mm of the jaw bar; tissue, most of its support is on the nodes the simulator marks for
  the jaw): P / R / F1 of the extracted contact, and F1 of the true-input contact over every frame of
  every attached query, covered or not (the oracle rung: what Eqs. (3)-(4) themselves lose against
  holding).
- **jaw acc**: fraction of (t, tool) samples where ``tools.jaw_closed`` equals gt ``jaw_closed``.
- **grasp err** (median, mm): for each tool with a ground-truth grasp point (``outcome.json``), at its
  first ground-truth contact onset ``t_on`` the query whose contact rises most within ``[t_on, t_on + 15)``
  (``flowkit.sim.grading.grasp_point_errors_m``), at its position at ``t_on`` vs. the true grasp point,
  along the needle's arc for the needle tasks, Euclidean for tissue; for the extracted contact and for the
  true-input contact (whose floor is the query spacing: 64 farthest-point samples over the object). A tool
  whose contact never rises there counts as a miss (inf; the median ignores it only while misses are fewer
  than half).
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

NEEDLE_TASKS = ("needle_pickup", "needle_handover")  # rigid objects: the bar rule and the arc distance


def contact_config(overrides: list[str]):
    """The contact stage's config of this run: the default pipeline's, with the same ``--set`` overrides."""
    from flowkit.etl.pipeline import load_pipeline

    pipeline = load_pipeline("default", overrides)
    return pipeline.stages[pipeline.index("contact")].config


def evaluate_episode(rec_dir: Path, cache_dir: Path, task: str = "", contact_cfg=None) -> dict:
    """Metrics of one extracted episode (``cache_dir`` is the stage cache root) against ``rec_dir/gt``."""
    from flowkit.etl.cache import load_array
    from flowkit.sim.grading import (
        attach_queries,
        engaged_queries,
        grade_contact,
        grasp_point_errors_m,
        true_input_contact,
    )
    from flowkit.sim.truth_dataset import recording_tool_arms

    ep = rec_dir.name
    c = cache_dir / "episodes" / ep
    ld = lambda s, a: np.asarray(load_array(c / s / a))
    q = ld("splines", "queries_smooth_m").astype(np.float64)  # (T, K, 3) object frame
    cov = ld("splines", "coverage").astype(bool)
    origin = ld("lift3d", "origin_world_m")
    contact = ld("contact", "contact")
    jaw_closed = ld("tools", "jaw_closed")
    gt = rec_dir / "gt"
    gt_tracks = np.load(gt / "tracks_world_m.npy").astype(np.float64)
    gt_vis = np.load(gt / "track_visible.npy").astype(bool)
    gt_contact = np.load(gt / "contact.npy")  # (T, M, A)
    gt_jaw = np.load(gt / "jaw_closed.npy").astype(bool)
    gt_jaw_pts = np.load(gt / "jaw_points_world_m.npy").astype(np.float64)  # (T, A, 3, 3)
    outcome = json.loads((gt / "outcome.json").read_text())
    tools = recording_tool_arms(rec_dir)
    qw = q + origin
    tq = attach_queries(qw, cov, gt_tracks, gt_vis)
    out: dict = {"episode": ep}
    flow_err = []
    first = np.argmax(cov, axis=0)
    for k in np.flatnonzero(tq.attached):
        t0 = first[k]
        disp_gt = tq.position_world_m[:, k] - tq.position_world_m[t0, k]
        disp_est = qw[:, k] - qw[t0, k]
        flow_err.extend(np.linalg.norm(disp_est[cov[:, k]] - disp_gt[cov[:, k]], axis=-1))
    out["flow_err_mm"] = 1000 * np.asarray(flow_err)
    out["frame0_offset_mm"] = 1000 * tq.offset_m[tq.attached]
    out["lost"] = 1.0 - float(cov[-1].mean())
    c_true = true_input_contact(tq, gt_jaw_pts[:, tools], gt_jaw[:, tools], contact_cfg)
    engaged = engaged_queries(tq, gt_contact, gt_jaw_pts, rigid=task in NEEDLE_TASKS)
    out["perception"] = grade_contact(contact, c_true, cov)
    out["engagement"] = grade_contact(contact, engaged, cov)
    # The oracle rung on every attached query and frame: the true trajectory exists where tracking lost it.
    out["engagement_true"] = grade_contact(c_true, engaged, np.broadcast_to(tq.attached, cov.shape))
    n = min(jaw_closed.shape[1], len(tools))  # extracted tool i is the recording's arm tools[i]
    out["jaw_acc"] = float((jaw_closed[:, :n] == gt_jaw[:, tools[:n]]).mean())
    points = outcome.get("grasp_point_world_m", {}) or {}
    arc = task in NEEDLE_TASKS
    out["grasp_err_mm"] = [1000 * e for e in grasp_point_errors_m(qw, cov, contact, gt_contact, points, gt_tracks, arc=arc)]
    tq_pos = np.nan_to_num(tq.position_world_m, nan=np.inf)
    out["grasp_err_true_mm"] = [1000 * e for e in grasp_point_errors_m(tq_pos, cov, c_true, gt_contact, points,
                                                                      gt_tracks, arc=arc)]
    return out


def episode_dirs(folder: Path, limit: int | None) -> list[Path]:
    """The recordings (sub-folders with gt/) of one task folder, sorted, at most ``limit``."""
    eps = sorted(p for p in folder.iterdir() if (p / "gt").is_dir())
    return eps[:limit] if limit else eps


def _median_hits(values: list[float]) -> str:
    ge = np.asarray(values, float)
    misses = int(np.isinf(ge).sum())
    med = float(np.median(ge)) if ge.size else float("nan")
    return f"{med:.2f} ({ge.size - misses}/{ge.size})"


def summarize(task: str, res: list[dict], n_total: int, fps: float) -> str:
    """One markdown table row."""
    from flowkit.sim.grading import ContactGrade

    cat = lambda key: np.concatenate([r[key] for r in res]) if res else np.array([np.nan])
    fe, off = cat("flow_err_mm"), cat("frame0_offset_mm")
    if fe.size == 0:
        fe = np.array([np.nan])
    pg, eg, et = (sum((r[k] for r in res), ContactGrade()) for k in ("perception", "engagement", "engagement_true"))
    lost = np.mean([r["lost"] for r in res]) if res else float("nan")
    jaw = np.mean([r["jaw_acc"] for r in res]) if res else float("nan")
    prf = lambda g: f"{g.precision:.2f} / {g.recall:.2f} / {g.f1:.2f}"
    return (
        f"| {task} | {len(res)}/{n_total} | {np.median(fe):.2f} / {np.percentile(fe, 90):.2f} | {np.median(off):.2f} | "
        f"{lost:.2f} | {jaw:.3f} | {pg.mean_abs_error:.3f} / {prf(pg)} | {prf(eg)} | {et.f1:.2f} | "
        f"{_median_hits([g for r in res for g in r['grasp_err_mm']])} | "
        f"{_median_hits([g for r in res for g in r['grasp_err_true_mm']])} | {fps:.1f} |"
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
        ccfg = contact_config(args.overrides)
        res = [evaluate_episode(chosen / e.episode, rep.cache_dir, task, ccfg) for e in rep.episodes if e.ok]
        rows.append(summarize(task, res, len(rep.episodes), frames / wall))
        stage_lines.append(f"- {task}: " + ", ".join(f"{k} {v:.1f}" for k, v in stage_s.items())
                           + f" s ({frames} frames, wall {wall:.1f} s)")
    print()
    print("| task | episodes | track err median / p90 (mm) | frame-0 offset median (mm) | lost | jaw acc | "
          "perception grade: mean abs err / P / R / F1 | engagement grade: P / R / F1 | engagement F1 of true inputs | "
          "grasp err median (mm) (hits/tools) | grasp err, true inputs | extract frames/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    print()
    print("Stage seconds (summed over episodes):")
    for s in stage_lines:
        print(s)


if __name__ == "__main__":
    main()
