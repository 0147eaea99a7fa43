"""Where the extracted contact goes wrong: jaw closure, jaw midpoint, visibility, Eq. (3)-(4) parameters.

Run (after ``bench_extraction.py`` filled the stage cache of the same episodes):
    .venv/bin/python benchmarks/analyze_contact.py --videos /tmp/lead/vids --work WORK --episodes 20 [--tasks ...]
        [--set contact.field=value ...]

Reads ``WORK/cache/<task>/episodes/<episode>/`` (the stage arrays) and ``VIDEOS/<task>/<episode>/gt/``, and
prints per task:

- **jaw closure by phase**: per simulator phase (``gt/phases.json``), the (t, tool) samples where the gt jaw is
  open but the extracted ``g_t`` reads closed (``open->closed``), and the converse (``closed->open``).
- **jaw midpoint error by phase**: ``|p^jaw_t - gt grasp centre|`` (median, mm; the gt centre is halfway
  between the gt base and the gt tips' midpoint, as the simulator's contact rule), and of its two parts
  (the base keypoint vs gt base, the tips' midpoint vs gt tips' midpoint), over frames where p^jaw exists.
- **contact counterfactual ladder**: the contact recomputed with Eq. (3)-(4) while the extracted inputs are
  replaced one by one by their ground truth: (1) as extracted; (2) gt closure ``g_t``; (3) and the gt grasp
  centre as ``p^jaw_t``; (4) and the queries' true visibility; (5) and the queries' true positions, which
  is the perception grade's reference itself (``flowkit.sim.grading``: true inputs). Each rung is scored
  both ways, on the covered samples: the engagement grade (P / R / F1 of ``c > 0.5`` against physical
  holding) and the perception grade (mean |c - c_true| and F1 against the true-input contact, which is
  0 / 1 at rung 5 by construction). The change at each rung is what that input costs; what rung 5 still
  misses against holding comes from ``d_prox``, ``lambda`` and the filter's lag (``alpha``, ``gamma``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from flowkit.etl.stages.contact import ContactFilteredConfig
from flowkit.sim.grading import (
    ContactGrade,
    attach_queries,
    engaged_queries,
    grade_contact,
    grasp_point_errors_m,
    true_input_contact,
)
from flowkit.sim.truth_dataset import filtered_contact, jaw_midpoint_world, recording_tool_arms

_spec = importlib.util.spec_from_file_location("bench_extraction", Path(__file__).with_name("bench_extraction.py"))
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)  # type: ignore[union-attr]

STEPS = ("extracted", "+gt closure", "+gt p^jaw", "+true visibility", "+true query pos (= true inputs)")


def analyze_episode(rec: Path, cache: Path, params: dict) -> dict:
    """All counts of one episode (see the module docstring)."""
    from flowkit.etl.cache import load_array

    c = cache / "episodes" / rec.name

    def ld(stage: str, name: str) -> np.ndarray:
        return np.asarray(load_array(c / stage / name))

    q = ld("splines", "queries_smooth_m").astype(np.float64)
    cov = ld("splines", "coverage").astype(bool)
    vis = ld("lift3d", "visibility").astype(bool) & cov
    origin = ld("lift3d", "origin_world_m").astype(np.float64)
    closed = ld("tools", "jaw_closed").astype(bool)
    mid = ld("tools", "jaw_midpoint_obj_m").astype(np.float64)
    kp = ld("tools", "jaw_points_obj_m").astype(np.float64)
    gt = rec / "gt"
    gt_tracks = np.load(gt / "tracks_world_m.npy").astype(np.float64)
    gt_contact = np.load(gt / "contact.npy")
    gt_jaw = np.load(gt / "jaw_closed.npy").astype(bool)
    gt_pts = np.load(gt / "jaw_points_world_m.npy").astype(np.float64)
    outcome = json.loads((gt / "outcome.json").read_text())
    phases = json.loads((gt / "phases.json").read_text())["phases"]
    T = cov.shape[0]
    # Extracted tool i is the prompts' tool i, the recording's arm tools[i].
    task = json.loads((rec / "meta.json").read_text()).get("task_name", "")
    tools = recording_tool_arms(rec)
    n = min(closed.shape[1], len(tools))
    tools = tools[:n]
    center_obj = jaw_midpoint_world(gt_pts[:, tools]) - origin
    holding = gt_contact.any(axis=1)[:, tools]
    gt_pts_all = gt_pts
    gt_jaw, gt_pts = gt_jaw[:, tools], gt_pts[:, tools]
    out: dict = {"jaw": defaultdict(lambda: np.zeros(3, int)), "mid": defaultdict(list), "base": defaultdict(list),
                 "tips": defaultdict(list)}
    for t in range(T):
        for i in range(n):
            rec_ = out["jaw"][phases[t]]
            rec_[0] += 1
            rec_[1] += int(closed[t, i] and not gt_jaw[t, i])
            rec_[2] += int(gt_jaw[t, i] and not closed[t, i])
            if np.all(np.isfinite(mid[t, i])):
                out["mid"][phases[t]].append(1000 * np.linalg.norm(mid[t, i] - center_obj[t, i]))
                out["base"][phases[t]].append(1000 * np.linalg.norm(kp[t, i, 2] - (gt_pts[t, i, 2] - origin)))
                tm = 0.5 * (kp[t, i, 0] + kp[t, i, 1])
                out["tips"][phases[t]].append(
                    1000 * np.linalg.norm(tm - (0.5 * (gt_pts[t, i, 0] + gt_pts[t, i, 1]) - origin)))
    # Each covered query's true trajectory and visibility, and the two grades' references (flowkit.sim.grading).
    qw = q + origin
    tq = attach_queries(qw, cov, gt_tracks, np.load(gt / "track_visible.npy").astype(bool))
    pos_true = tq.position_world_m - origin
    engaged = engaged_queries(tq, gt_contact, gt_pts_all, rigid=task in bench.NEEDLE_TASKS)
    cfg = ContactFilteredConfig(**params)
    c_true = true_input_contact(tq, gt_pts, gt_jaw, cfg)
    out["steps"], out["perception"] = [], []
    points = outcome.get("grasp_point_world_m", {}) or {}
    for s in range(len(STEPS)):
        g = gt_jaw if s >= 1 else closed[:, :n]
        p = center_obj if s >= 2 else mid[:, :n]
        v = tq.visible if s >= 3 else vis
        qq = pos_true if s >= 4 else q
        cc = filtered_contact(np.nan_to_num(qq, nan=np.inf), v, p, g, cfg)
        eg = grade_contact(cc, engaged, cov)
        out["steps"].append(np.array([eg.tp, eg.fp, eg.fn]))
        out["perception"].append(grade_contact(cc, c_true, cov))
        qpos = np.nan_to_num(qq, nan=np.inf) + origin if s >= 4 else qw
        out.setdefault("grasp", []).append([1000 * x for x in grasp_point_errors_m(
            qpos, cov, cc, gt_contact, points, gt_tracks, arc=task in bench.NEEDLE_TASKS)])
    # Bias of the positions Eq. (3) compares, on the gt-contact samples: query (smoothed - true) and
    # p^jaw (extracted - gt centre), object frame (= world orientation), mean vector, mm.
    sel = engaged & cov
    out["q_bias"] = 1000 * (q - pos_true)[sel]
    jb = []
    for i in range(n):
        ok = gt_jaw[:, i] & holding[:, i] & np.all(np.isfinite(mid[:, i]), axis=-1)
        jb.append(1000 * (mid[ok, i] - center_obj[ok, i]))
    out["jaw_bias"] = np.concatenate(jb) if jb else np.zeros((0, 3))
    return out


def _phase_median(res: list[dict], key: str, phase: str) -> float:
    """Median of the per-sample errors ``key`` of one phase over all episodes, mm (NaN when none)."""
    vals = [np.asarray(r[key][phase]) for r in res if r[key][phase]]
    return float(np.median(np.concatenate(vals))) if vals else float("nan")


def _prf(tp: int, fp: int, fn: int) -> str:
    P = tp / (tp + fp) if tp + fp else float("nan")
    R = tp / (tp + fn) if tp + fn else float("nan")
    F = 2 * P * R / (P + R) if P + R else 0.0
    return f"{P:.2f} / {R:.2f} / {F:.2f} (TP {tp}, FP {fp}, FN {fn})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--tasks", nargs="+", default=["needle_pickup", "single_reveal", "bimanual_reveal", "needle_handover"])
    ap.add_argument("--d-prox-mm", type=float, default=5.0)
    ap.add_argument("--lambda-mm", type=float, default=2.0)
    ap.add_argument("--alpha", type=float, default=0.3)
    ap.add_argument("--gamma", type=float, default=0.8)
    args = ap.parse_args()
    params = {"d_prox_mm": args.d_prox_mm, "lambda_mm": args.lambda_mm, "alpha": args.alpha, "gamma": args.gamma}
    for task in args.tasks:
        eps = bench.episode_dirs(args.videos / task, args.episodes)
        res = [analyze_episode(e, args.work / "cache" / task, params) for e in eps]
        print(f"\n### {task} ({len(res)} episodes)\n")
        print("| phase | samples | gt open -> read closed | gt closed -> read open | p^jaw err med (mm) | base err med | tips-mid err med |")
        print("|---|---|---|---|---|---|---|")
        order = []
        for r in res:
            for ph in r["jaw"]:
                if ph not in order:
                    order.append(ph)
        for ph in order:
            j = sum((r["jaw"][ph] for r in res if ph in r["jaw"]), np.zeros(3, int))
            m = [_phase_median(res, key, ph) for key in ("mid", "base", "tips")]
            print(f"| {ph} | {j[0]} | {j[1]} ({j[1] / j[0]:.2f}) | {j[2]} ({j[2] / j[0]:.2f}) | {m[0]:.1f} | "
                  f"{m[1]:.1f} | {m[2]:.1f} |")
        print("\n| contact inputs | engagement grade P / R / F1 | perception grade mean abs err / F1 | "
              "grasp err med (mm) (hits/tools) |")
        print("|---|---|---|---|")
        for s, name in enumerate(STEPS):
            tp, fp, fn = (int(x) for x in sum(r["steps"][s] for r in res))
            pg = sum((r["perception"][s] for r in res), ContactGrade())
            ge = np.array([g for r in res for g in r["grasp"][s]])
            print(f"| {name} | {_prf(tp, fp, fn)} | {pg.mean_abs_error:.3f} / {pg.f1:.2f} | "
                  f"{np.median(ge):.2f} ({int(np.isfinite(ge).sum())}/{ge.size}) |")
        qb, jb = np.concatenate([r["q_bias"] for r in res]), np.concatenate([r["jaw_bias"] for r in res])
        print(f"\nOn gt-contact samples (mm, world axes): query smoothed - true: mean {np.round(qb.mean(0), 2)}, "
              f"median |.| {np.median(np.linalg.norm(qb, axis=1)):.2f}; p^jaw - gt centre while holding: mean "
              f"{np.round(jb.mean(0), 2)}, median |.| {np.median(np.linalg.norm(jb, axis=1)):.2f}")


if __name__ == "__main__":
    main()
