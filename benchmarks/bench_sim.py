"""Simulator benchmark: scripted-expert success rate per task and robot, soft-body stability, recording
throughput, and SGBM depth error against the rendered depth.

    .venv/bin/python benchmarks/bench_sim.py success --seeds 50 --robots dvrk lapsurgie --log /tmp/sim/success.jsonl
    .venv/bin/python benchmarks/bench_sim.py throughput --episodes 2 --workers 2
    .venv/bin/python benchmarks/bench_sim.py depth --out /tmp/sim/depth
    .venv/bin/python benchmarks/bench_sim.py success --seeds 3 --tasks needle_pickup          # quick

``success`` runs every episode with ``EpisodeConfig.render_frames=False``: the physics, the expert and the
ground truth run in full, and only the success check renders (one left segmentation at 320x240, enough
pixels to judge visibility; resolution does not change the physics). One JSON line per episode goes to
``--log`` as it finishes, and a rerun with the same ``--log`` skips the episodes already there, so a long
run can be resumed. Its soft-task episodes (``single_reveal``, ``bimanual_reveal``) are the stability
sample: NaN / explosion count and the fastest soft node over all of them.

``throughput`` records full episodes with ``record`` (videos, masks, depth) at 640x480 and 320x240 with
``--workers`` processes and reports stereo frames per wall-clock second.

``depth`` records one episode at 640x480, runs ``flowkit extract --until depth`` on it, and compares the
SGBM depth with the rendered depth (``gt/masks.npz: depth_left_m``) on object and tissue pixels.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flowkit.sim.camera import StereoCameraConfig
from flowkit.sim.episode import EpisodeConfig, run_episode
from flowkit.sim.record import RecordConfig, record
from flowkit.sim.tasks import available_tasks, get_task

#: Resolution of the one segmentation the success check renders in the success runs.
CHECK_RESOLUTION = (320, 240)


def robot_label(robot: str, options: dict[str, float]) -> str:
    """``lapsurgie`` or ``lapsurgie[lag_time_constant_s=0.05,noise_std_mm=0.3]`` (rows of the log)."""
    return robot if not options else f"{robot}[{','.join(f'{k}={v:g}' for k, v in sorted(options.items()))}]"


def run_success_episode(task: str, robot: str, seed: int, options: dict[str, float] | None = None) -> dict:
    """One scripted-expert episode without per-frame rendering; a JSON-able summary.

    ``options``: robot config overrides; a robot whose config has a ``seed`` (LapSurgie's controller noise)
    gets the episode seed, so noise differs between episodes.
    """
    import dataclasses

    from flowkit.robots.registry import robot_class

    t0 = time.perf_counter()
    w, h = CHECK_RESOLUTION
    opts = dict(options or {})
    if opts and "seed" in {f.name for f in dataclasses.fields(robot_class(robot).config_class)}:
        opts["seed"] = seed
    robot_name, robot = robot, robot_label(robot, dict(options or {}))
    try:
        d = run_episode(EpisodeConfig(task=task, robot=robot_name, seed=seed, render_frames=False,
                                      robot_options=tuple(opts.items()),
                                      camera=StereoCameraConfig(width=w, height=h)))
    except Exception as e:  # noqa: BLE001 -- an episode that cannot run counts as a failure, with the reason
        return {"task": task, "robot": robot, "seed": seed, "success": False,
                "reason": f"error: {type(e).__name__}: {e}", "frames": 0, "wall_s": time.perf_counter() - t0,
                "max_node_speed_m_s": None, "finite": None, "unstable": False}
    return {
        "task": task, "robot": robot, "seed": seed, "success": bool(d.outcome.success), "reason": d.outcome.reason,
        "frames": d.num_frames, "wall_s": round(time.perf_counter() - t0, 2),
        "max_node_speed_m_s": d.max_node_speed_m_s if get_task(task).deformable else None,
        "finite": bool(np.all(np.isfinite(d.tracks_world_m))),
        "unstable": d.outcome.reason.startswith("unstable"),
    }


def _read_log(log: Path | None) -> list[dict]:
    if log is None or not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def success_rates(tasks, robots, seeds: int, log: Path | None, options: dict[str, float] | None = None,
                  first_seed: int = 0) -> list[dict]:
    """Run (or resume from ``log``) seeds first_seed..first_seed+seeds-1 of every task and robot; returns
    their episode rows."""
    rows = _read_log(log)
    labels = {robot_label(r, options or {}): r for r in robots}
    done = {(r["task"], r["robot"], r["seed"]) for r in rows}
    # Seeds outermost: a run stopped early has about the same number of seeds for every task and robot.
    chosen = range(first_seed, first_seed + seeds)
    for s in chosen:
        for label, robot in labels.items():
            for task in tasks:
                if (task, label, s) in done:
                    continue
                row = run_success_episode(task, robot, s, options)
                rows.append(row)
                if log is not None:
                    with log.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                print(f"{task:16s} {label:10s} seed {s:3d} {'ok ' if row['success'] else 'FAIL'} "
                      f"{row['wall_s']:6.1f} s  {row['reason'][:100]}", flush=True)
    return [r for r in rows if r["task"] in tasks and r["robot"] in labels and r["seed"] in chosen]


def summarize_success(rows: list[dict]) -> dict:
    """Per task/robot: successes, seeds run, rate, failing seeds with reasons."""
    out: dict = {}
    for r in sorted(rows, key=lambda r: (r["robot"], r["task"], r["seed"])):
        s = out.setdefault(f"{r['task']}/{r['robot']}", {"success": 0, "seeds": 0, "wall_s": 0.0, "failures": {}})
        s["seeds"] += 1
        s["success"] += int(r["success"])
        s["wall_s"] = round(s["wall_s"] + r["wall_s"], 1)
        if not r["success"]:
            s["failures"][r["seed"]] = r["reason"][:160]
    for s in out.values():
        s["rate"] = round(s["success"] / s["seeds"], 3)
    return out


def summarize_stability(rows: list[dict]) -> dict:
    """Soft-task episodes of the success run counted together: unstable / non-finite, fastest node."""
    soft = [r for r in rows if r["max_node_speed_m_s"] is not None]
    if not soft:
        return {}
    speeds = np.array([r["max_node_speed_m_s"] for r in soft])
    return {
        "episodes": len(soft), "unstable": sum(int(r["unstable"]) for r in soft),
        "non_finite": sum(int(not r["finite"]) for r in soft),
        "errors": sum(int(r["reason"].startswith("error")) for r in soft),
        "max_node_speed_m_s": round(float(speeds.max()), 4),
        "median_max_node_speed_m_s": round(float(np.median(speeds)), 4),
        "by_task": {t: {"episodes": int(sum(r["task"] == t for r in soft)),
                        "max_node_speed_m_s": round(float(max(r["max_node_speed_m_s"] for r in soft
                                                              if r["task"] == t)), 4)}
                    for t in sorted({r["task"] for r in soft})},
    }


def throughput(task: str, robot: str, episodes: int, workers: int, resolutions) -> dict:
    """Stereo frames per wall-clock second of ``record`` (videos, masks, depth written) per resolution."""
    import resource

    def cpu_s() -> float:  # this process plus its finished worker processes
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.process_time() + ru.ru_utime + ru.ru_stime

    out = {}
    for w, h in resolutions:
        with tempfile.TemporaryDirectory() as tmp:
            t0, c0 = time.perf_counter(), cpu_s()
            res = record(RecordConfig(task=task, robot=robot, episodes=episodes, out=Path(tmp), workers=workers,
                                      resolution=(w, h)))
            wall, cpu = time.perf_counter() - t0, cpu_s() - c0
        frames = sum(r.num_frames for r in res)
        # CPU time per frame is the figure to compare across runs on a shared machine; wall-clock fps
        # depends on how much of the 2 cores the other jobs leave.
        out[f"{w}x{h}"] = {"stereo_frames": frames, "wall_s": round(wall, 1), "fps": round(frames / wall, 2),
                           "cpu_s": round(cpu, 1), "cpu_ms_per_frame": round(1000 * cpu / frames, 1),
                           "episodes": episodes, "workers": workers, "task": task, "robot": robot}
        print(f"throughput {task} {w}x{h} workers={workers}: {frames / wall:.2f} stereo frames/s, "
              f"{1000 * cpu / frames:.0f} CPU ms per frame", flush=True)
    return out


def throughput_of_source(src: Path, args: list[str]) -> dict:
    """The ``throughput`` section run in a subprocess that imports ``flowkit`` from the checkout ``src``
    (e.g. the previous commit), so before/after numbers come from the same benchmark run and machine load."""
    import os

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "baseline.json"
        env = {**os.environ, "PYTHONPATH": str(Path(src).resolve())}
        # Run from outside the repository: the current directory would shadow PYTHONPATH.
        subprocess.run([sys.executable, str(Path(__file__).resolve()), "throughput", *args, "--json", str(out)],
                       check=True, env=env, cwd=tmp)
        return json.loads(out.read_text())["throughput"]


def depth_error(task: str, robot: str, seed: int, out: Path, max_frames: int | None) -> dict:
    """Median |SGBM depth - rendered depth| (mm) on tissue/object pixels of one 640x480 episode."""
    out.mkdir(parents=True, exist_ok=True)
    rec_dir = out / "videos"
    res = record(RecordConfig(task=task, robot=robot, episodes=1, seed=seed, out=rec_dir, resolution=(640, 480),
                              max_frames=max_frames))
    ep = res[0].path
    ext = out / "extract"
    cmd = [str(Path(sys.executable).with_name("flowkit")), "extract", str(rec_dir), "--out", str(ext),
           "--until", "depth"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    cache = Path(f"{ext}.flowkit-cache")
    from flowkit.etl.cache import load_array

    depth_files = sorted(cache.glob(f"**/{ep.name}/depth/depth_m.*")) or sorted(cache.glob("**/depth_m.*"))
    if not depth_files:
        raise FileNotFoundError(f"no depth_m.fkz / depth_m.npy under {cache}")
    sgbm = np.asarray(load_array(depth_files[0])).astype(np.float64)  # (T, H, W) metres, left rectified
    gt = np.load(ep / "gt" / "masks.npz")
    rendered = gt["depth_left_m"].astype(np.float64)  # (T, H, W) metres, left raw (= rectified here)
    masks_obj, masks_tools = gt["masks_object"].astype(bool), gt["masks_tools"] > 0
    T = min(len(sgbm), len(rendered))
    sgbm, rendered, masks_obj, masks_tools = sgbm[:T], rendered[:T], masks_obj[:T], masks_tools[:T]
    calib = json.loads((ep / "calibration.json").read_text())
    # The sim's rig is ideal (R = I, no distortion, K1 = K2): rectification must be the identity, so the
    # rectified left frame of the depth stage is the raw left frame the rendered depth lives in.
    rect_dir = depth_files[0].parent.parent / "rectify"
    K1 = np.asarray(calib["left"]["K"], float)
    K_rect, R1 = np.load(rect_dir / "K_rect.npy"), np.load(rect_dir / "R1.npy")
    r1_deg = float(np.degrees(np.arccos(np.clip((np.trace(R1) - 1) / 2, -1.0, 1.0))))
    rectification = {"max_abs_K_rect_minus_K_px": float(np.abs(K_rect - K1).max()), "R1_angle_deg": r1_deg,
                     "baseline_m": float(np.load(rect_dir / "baseline_m.npy").ravel()[0])}
    far = StereoCameraConfig().far_m
    # Tissue: everything the camera sees that is not a tool and not background (the bed, flap, shell,
    # needle, ...); object: the manipulated object's pixels only.
    scene = (rendered < 0.99 * far) & ~masks_tools
    valid = np.isfinite(sgbm) & (sgbm > 0)
    out_stats = {"episode": ep.name, "frames": int(T), "extract_wall_s": round(wall, 1),
                 "depth_file": str(depth_files[0].relative_to(cache)), "rectification": rectification}
    for name, m in (("tissue", scene), ("object", masks_obj & ~masks_tools)):
        sel = m & valid
        signed_mm = 1000.0 * (sgbm[sel] - rendered[sel])
        err_mm = np.abs(signed_mm)
        fb = rectification["baseline_m"] * float(K_rect[0, 0])
        disp_err_px = np.abs(fb / sgbm[sel] - fb / rendered[sel])
        out_stats[name] = {
            # valid_fraction: SGBM matches only inside the masks stage's ROI (object and tools plus a margin)
            # and where the left-right check passes; the error is over those pixels.
            "pixels": int(m.sum()), "valid_fraction": round(float(sel.sum() / max(m.sum(), 1)), 3),
            "median_abs_err_mm": round(float(np.median(err_mm)), 3) if err_mm.size else None,
            "p90_abs_err_mm": round(float(np.percentile(err_mm, 90)), 3) if err_mm.size else None,
            # A bias here (rather than spread) would mean a pixel-convention mismatch between renderer and K.
            "median_signed_err_mm": round(float(np.median(signed_mm)), 3) if err_mm.size else None,
            "median_abs_disparity_err_px": round(float(np.median(disp_err_px)), 4) if err_mm.size else None,
            "median_depth_mm": round(float(1000 * np.median(rendered[m])), 1) if m.any() else None,
        }
    print(json.dumps(out_stats, indent=2), flush=True)
    return out_stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="section", required=True)
    s = sub.add_parser("success", help="scripted-expert success per task and robot (+ soft-body stability)")
    s.add_argument("--seeds", type=int, default=50)
    s.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed+seeds-1")
    s.add_argument("--tasks", nargs="*", default=None)
    s.add_argument("--robots", nargs="*", default=["dvrk", "lapsurgie"])
    s.add_argument("--log", type=Path, default=None, help="JSON lines, one per episode; resumes from it")
    s.add_argument("--robot-option", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="robot config overrides, e.g. lag_time_constant_s=0.05 noise_std_mm=0.3 (LapSurgie)")
    t = sub.add_parser("throughput", help="recording throughput (stereo frames/s)")
    t.add_argument("--task", default="needle_pickup")
    t.add_argument("--robot", default="dvrk")
    t.add_argument("--episodes", type=int, default=2)
    t.add_argument("--workers", type=int, default=2)
    t.add_argument("--resolutions", nargs="*", default=["640x480", "320x240"])
    t.add_argument("--baseline-src", type=Path, default=None,
                   help="also measure the flowkit checkout in this folder first (before/after in one run)")
    d = sub.add_parser("depth", help="SGBM depth error against the rendered depth (mm)")
    d.add_argument("--task", default="single_reveal")
    d.add_argument("--robot", default="dvrk")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--max-frames", type=int, default=None)
    d.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "bench_sim_depth")
    for p_ in (s, t, d):
        p_.add_argument("--json", type=Path, default=None, help="write the section's results as JSON here")
    args = ap.parse_args()
    if args.section == "success":
        options = {k: float(v) for k, v in (o.split("=", 1) for o in args.robot_option)}
        rows = success_rates(args.tasks or available_tasks(), args.robots, args.seeds, args.log, options,
                             first_seed=args.first_seed)
        results = {"success": summarize_success(rows), "stability": summarize_stability(rows)}
    elif args.section == "throughput":
        res = [tuple(int(v) for v in r.split("x")) for r in args.resolutions]
        import flowkit

        results = {}
        if args.baseline_src is not None:
            sub_args = ["--task", args.task, "--robot", args.robot, "--episodes", str(args.episodes),
                        "--workers", str(args.workers), "--resolutions", *args.resolutions]
            results["throughput_baseline"] = {"src": str(args.baseline_src),
                                              **throughput_of_source(args.baseline_src, sub_args)}
        results["throughput"] = {"src": str(Path(flowkit.__file__).parent.parent),
                                 **throughput(args.task, args.robot, args.episodes, args.workers, res)}
    else:
        results = {"depth": depth_error(args.task, args.robot, args.seed, args.out, args.max_frames)}
    text = json.dumps(results, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
