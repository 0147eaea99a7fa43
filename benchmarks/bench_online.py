"""Online perception latency: milliseconds per frame per stage of :class:`flowkit.etl.online.OnlinePerception`.

Records one simulated episode per resolution (``flowkit.sim.record``), decodes its frames into memory (a
live camera hands frames over decoded, so decoding is not timed), then steps the online driver through
them with the default pipeline. Frame 0 (GrabCut segmentation from the prompts, query sampling, object
origin) is reported apart from the steady state (frames 1..T-1). Before the timed pass one frame is
stepped and the driver reset, so library imports (open3d, ...) are not counted. Stage times are wall
times (``OnlineObservation.timings_ms``); the second table is CPU time (``OnlineObservation.cpu_ms``),
the figure to read on a shared, loaded machine (with ``--threads 1`` it is what the wall time would be on
an idle core).

Run: .venv/bin/python benchmarks/bench_online.py [--frames 45] [--resolutions 320x240,640x480]
     [--task needle_pickup] [--seed 0] [--threads 1] [--set stage.field=value ...]
Prints a markdown table (copied into docs/extraction.md, "Offline and online").
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def record_episode(root: Path, task: str, seed: int, resolution: tuple[int, int], frames: int) -> Path:
    from flowkit.sim.record import RecordConfig, record

    res = record(RecordConfig(task=task, robot="dvrk", episodes=1, out=root, seed=seed, resolution=resolution,
                              max_frames=frames))
    return Path(res[0].path)


def decoded_frames(episode: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    from flowkit.io import discover_episodes, open_source

    spec = discover_episodes(episode)[0]
    return [(np.ascontiguousarray(f.left), np.ascontiguousarray(f.right)) for f in open_source(spec).frames()]


def run(episode: Path, overrides: list[str]) -> tuple[list[dict[str, float]], int]:
    """Per-frame timings (ms per stage) of one pass over ``episode``, after a warm-up frame."""
    from flowkit.etl.online import OnlinePerception

    frames = decoded_frames(episode)
    op = OnlinePerception.from_recording_meta(episode / "calibration.json", episode / "prompts.json",
                                              overrides=tuple(overrides))
    op.step(*frames[0])  # warm-up: imports, OpenCV/open3d first-call costs
    op.reset()
    wall, cpu = [], []
    for left, right in frames:
        obs = op.step(left, right)
        wall.append(obs.timings_ms)
        cpu.append(obs.cpu_ms)
    return wall, cpu, len(frames)


def table(rows: dict[str, list[dict[str, float]]]) -> str:
    """Markdown: per stage and resolution, frame 0 and the steady state's median, mean and p95 (ms)."""
    stages = [s for s in next(iter(rows.values()))[0] if s != "total"] + ["total"]
    head = "| stage | " + " | ".join(f"{r} frame 0 | {r} median | {r} mean | {r} p95" for r in rows) + " |"
    sep = "|---|" + "---|" * (4 * len(rows))
    lines = [head, sep]
    for s in stages:
        cells = []
        for timings in rows.values():
            steady = np.array([t[s] for t in timings[1:]])
            cells += [f"{timings[0][s]:.1f}", f"{np.median(steady):.1f}", f"{steady.mean():.1f}",
                      f"{np.percentile(steady, 95):.1f}"]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=45, help="frames per recording (frame 0 + steady state)")
    ap.add_argument("--resolutions", default="320x240,640x480", help="comma-separated WxH")
    ap.add_argument("--task", default="needle_pickup")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV / OpenMP threads (the deploy loop's budget)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="stage.field=value")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import cv2

    cv2.setNumThreads(args.threads)
    rows: dict[str, list[dict[str, float]]] = {}
    cpu_rows: dict[str, list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="flowkit-bench-online-") as tmp:
        for res in args.resolutions.split(","):
            w, h = (int(x) for x in res.lower().split("x"))
            t0 = time.perf_counter()
            ep = record_episode(Path(tmp) / res, args.task, args.seed, (w, h), args.frames)
            t1 = time.perf_counter()
            rows[res], cpu_rows[res], n = run(ep, args.overrides)
            steady = np.array([t["total"] for t in rows[res][1:]])
            print(f"{res}: {n} frames of {ep.name} (recorded in {t1 - t0:.1f} s); steady state "
                  f"{np.median(steady):.1f} ms/frame median ({1000 / np.median(steady):.1f} frames/s)", flush=True)
    what = (f"{args.task} seed {args.seed}, {args.frames} frames, {args.threads} thread(s)"
            f"{', ' + ' '.join(args.overrides) if args.overrides else ''}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n### Online perception, wall ms per frame ({what}; load average {load:.1f} on {os.cpu_count()} cores)\n")
    print(table(rows))
    print(f"\n### Online perception, CPU ms per frame ({what})\n")
    print(table(cpu_rows))


if __name__ == "__main__":
    main()
