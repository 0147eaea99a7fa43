"""Simulator benchmark: scripted-expert success rate per task and robot, recording throughput, soft-body
stability.

    .venv/bin/python benchmarks/bench_sim.py --seeds 50 --stability 20 --out /tmp/bench_sim
    .venv/bin/python benchmarks/bench_sim.py --seeds 3 --tasks needle_pickup --skip-throughput   # quick

Success episodes run at 320x240 (resolution does not change the physics); throughput records full
episodes with ``record`` at 640x480 and 320x240 with ``--workers`` processes and reports stereo frames/s.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from flowkit.sim.camera import StereoCameraConfig
from flowkit.sim.episode import EpisodeConfig, run_episode
from flowkit.sim.record import RecordConfig, record
from flowkit.sim.tasks import available_tasks


def success_rates(tasks, robots, seeds: int) -> dict:
    """Scripted-expert success over seeds 0..seeds-1 per task and robot."""
    out = {}
    for robot in robots:
        for task in tasks:
            ok, reasons, t0 = 0, [], time.perf_counter()
            for s in range(seeds):
                try:
                    d = run_episode(EpisodeConfig(task=task, robot=robot, seed=s,
                                                  camera=StereoCameraConfig(width=320, height=240)))
                except Exception as e:  # noqa: BLE001 -- a robot that cannot run the task counts as failures, with the reason
                    reasons.append(f"error: {type(e).__name__}: {e}")
                    continue
                ok += int(d.outcome.success)
                if not d.outcome.success:
                    reasons.append(d.outcome.reason[:120])
            out[f"{task}/{robot}"] = {"success": ok, "seeds": seeds, "rate": ok / seeds,
                                      "wall_s": round(time.perf_counter() - t0, 1), "failures": reasons[:5]}
            print(f"{task:16s} {robot:10s} {ok}/{seeds}", flush=True)
    return out


def throughput(task: str, robot: str, episodes: int, workers: int) -> dict:
    """Stereo frames per second (wall clock) of ``record`` at two resolutions."""
    out = {}
    for w, h in ((640, 480), (320, 240)):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = record(RecordConfig(task=task, robot=robot, episodes=episodes, out=Path(tmp), workers=workers,
                                      resolution=(w, h)))
            wall = time.perf_counter() - t0
        frames = sum(r.num_frames for r in res)
        out[f"{w}x{h}"] = {"stereo_frames": frames, "wall_s": round(wall, 1), "fps": round(frames / wall, 2),
                           "episodes": episodes, "workers": workers, "task": task}
        print(f"throughput {task} {w}x{h} workers={workers}: {frames / wall:.2f} stereo frames/s", flush=True)
    return out


def stability(episodes: int) -> dict:
    """Soft-body tasks over seeds: count NaN/explosions, fastest node speed."""
    out = {}
    for task in ("single_reveal", "bimanual_reveal"):
        unstable, speeds = 0, []
        for s in range(episodes):
            d = run_episode(EpisodeConfig(task=task, seed=1000 + s, camera=StereoCameraConfig(width=64, height=48),
                                          fps=5.0))
            unstable += int("unstable" in d.outcome.reason or not np.all(np.isfinite(d.tracks_world_m)))
            speeds.append(d.max_node_speed_m_s)
        out[task] = {"episodes": episodes, "unstable": unstable, "max_node_speed_m_s": float(max(speeds)),
                     "median_max_node_speed_m_s": float(np.median(speeds))}
        print(f"stability {task}: {unstable}/{episodes} unstable, fastest node {max(speeds):.3f} m/s", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--robots", nargs="*", default=["dvrk"])
    ap.add_argument("--stability", type=int, default=20, help="episodes per soft task for the stability check")
    ap.add_argument("--throughput-episodes", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args()
    tasks = args.tasks or available_tasks()
    results = {"success": success_rates(tasks, args.robots, args.seeds)}
    if not args.skip_throughput:
        results["throughput"] = throughput("needle_pickup", args.robots[0], args.throughput_episodes, args.workers)
    if args.stability > 0:
        results["stability"] = stability(args.stability)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
