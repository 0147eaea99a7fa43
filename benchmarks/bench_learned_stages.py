"""Per-frame cost of ``disparity: raft`` and ``tracks2d: raft`` (torchvision RAFT) on this machine.

Random weights cost the same as the official ones (same architecture), so the checkpoints are made here:
nothing is downloaded. Each cell is the median wall time per frame over ``--frames`` frames after one warm-up
frame, through the stages' own ``process_frames`` (padding, normalisation, both flows, the checks).

    .venv/bin/python benchmarks/bench_learned_stages.py --threads 2 --frames 3

Prints a markdown table (model, image size, num_flow_updates, ms/frame for each stage); ``--roi`` adds a
``disparity: raft`` row with an object mask covering a quarter of the image (the crop the stage matches).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _ctx(w: int, h: int, num_frames: int):
    from flowkit.calib.rectify import compute_rectification
    from flowkit.calib.stereo import StereoCalibration
    from flowkit.etl.context import EpisodeContext
    from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt

    fx = 1.2 * w
    K = np.array([[fx, 0.0, (w - 1) / 2], [0.0, fx, (h - 1) / 2], [0.0, 0.0, 1.0]])
    calib = StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), image_size=(w, h), R=np.eye(3),
                              T=[-0.0041, 0, 0])
    u, v = 0.7 * w, 0.5 * h
    prompts = Prompts(object=ObjectPrompt(points=((w / 2, h / 2),), box=(w / 4, h / 4, 3 * w / 4, 3 * h / 4)),
                      tools=(ToolPrompt(name="psm1", jaw_tips=((u - 3, v + 8), (u + 3, v + 8)), jaw_base=(u, v)),),
                      source="bench", episode="bench")
    return EpisodeContext(episode="bench", num_frames=num_frames, fps=30.0, image_size=(w, h), calibration=calib,
                          rect=compute_rectification(calib), prompts=prompts)


def _frames(w: int, h: int, n: int, roi: bool) -> list[dict]:
    import cv2

    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.standard_normal((h + 64, w + 64)).astype(np.float32), (0, 0), 2.0)
    big = (128 + 100 * big / np.abs(big).max()).astype(np.uint8)
    out = []
    for t in range(n):
        left = np.repeat(big[8 + t:8 + t + h, 32:32 + w, None], 3, axis=2)
        right = np.repeat(big[8 + t:8 + t + h, 32 + 12:32 + 12 + w, None], 3, axis=2)
        item = {"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right),
                "masks.tool_mask": np.zeros((h, w), np.uint8)}
        if roi:
            obj = np.zeros((h, w), np.uint8)
            obj[h // 4:3 * h // 4, w // 4:3 * w // 4] = 1
            item["masks.object_mask"] = obj
        out.append(item)
    return out


def _time(gen) -> list[tuple[float, float]]:
    """(wall ms, process CPU ms summed over threads) of each item of ``gen``; CPU time is the steadier figure
    on a machine shared with other jobs."""
    times = []
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in gen:
        t1, c1 = time.perf_counter(), time.process_time()
        times.append((1000.0 * (t1 - t0), 1000.0 * (c1 - c0)))
        t0, c0 = t1, c1
    return times


def _med(times: list[tuple[float, float]]) -> str:
    return f"{statistics.median(t[0] for t in times):.0f} / {statistics.median(t[1] for t in times):.0f}"


def main() -> None:
    """Run the grid and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=3, help="timed frames per cell (after one warm-up frame)")
    ap.add_argument("--models", nargs="+", default=["raft_small", "raft_large"])
    ap.add_argument("--sizes", nargs="+", default=["320x240", "640x480"])
    ap.add_argument("--iters", nargs="+", type=int, default=[12, 6])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--roi", action="store_true", help="also time disparity with a quarter-image object mask")
    args = ap.parse_args()

    import torch
    from torchvision.models import optical_flow

    from flowkit.etl.stages.raft import RaftDisparityConfig, RaftDisparityStage, TracksRaft, TracksRaftConfig

    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_raft_"))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}, "
          f"{args.frames} timed frames per cell (median)\n")
    print("ms/frame as wall / CPU (process time, all threads)\n")
    print("| model | image | num_flow_updates | disparity: raft | tracks2d: raft |"
          + (" disparity: raft, quarter-image mask |" if args.roi else ""))
    print("|---|---|---|---|---|" + ("---|" if args.roi else ""))
    for model in args.models:
        ckpt = tmp / f"{model}.pth"
        torch.manual_seed(0)
        torch.save(getattr(optical_flow, model)(weights=None, progress=False).state_dict(), ckpt)
        for size in args.sizes:
            w, h = (int(v) for v in size.split("x"))
            n = args.frames + 1
            ctx = _ctx(w, h, n + 1)
            for iters in args.iters:
                common = {"checkpoint": str(ckpt), "model": model, "device": args.device, "num_flow_updates": iters}
                disp = RaftDisparityStage(RaftDisparityConfig(**common))
                d_ms = _time(disp.process_frames(ctx, {}, iter(_frames(w, h, n, roi=False))))[1:]
                queries = np.stack(np.meshgrid(np.linspace(0.3 * w, 0.7 * w, 8), np.linspace(0.3 * h, 0.7 * h, 8)),
                                   -1).reshape(-1, 2)
                tr = TracksRaft(TracksRaftConfig(**common))
                # frame 0 computes no flow, frame 1 warms up: the median is over the next ones
                t_ms = _time(tr.process_frames(ctx, {"queries": {"queries_uv": queries}},
                                               iter(_frames(w, h, n + 1, roi=False))))[2:]
                row = f"| {model} | {w}x{h} | {iters} | {_med(d_ms)} | {_med(t_ms)} |"
                if args.roi:
                    droi = RaftDisparityStage(RaftDisparityConfig(**common))
                    r_ms = _time(droi.process_frames(ctx, {}, iter(_frames(w, h, n, roi=True))))[1:]
                    row += f" {_med(r_ms)} |"
                print(row, flush=True)


if __name__ == "__main__":
    main()
