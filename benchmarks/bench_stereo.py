"""Foundation benchmarks: SGBM accuracy on Middlebury motorcycle and stereo throughput at 640x480.

Run: .venv/bin/python benchmarks/bench_stereo.py [--frames 150] [--episodes 2]
Prints markdown tables (copied into docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def motorcycle() -> None:
    import skimage.data as skdata

    from flowkit.etl.stages.disparity import SGBMConfig, compute_disparity

    left, right, gt = skdata.stereo_motorcycle()
    has_gt = np.isfinite(gt)
    print("\n### SGBM on Middlebury motorcycle (skimage.data.stereo_motorcycle, 741x500)\n")
    print("| config | bad > 2 px (valid px with GT) | bad > 2 px (all GT px, invalid = bad) | density | ms/pair |")
    print("|---|---|---|---|---|")
    # The pair is 2-5 m away with its own calibration: the endoscope working distance does not apply, the
    # fixed 64-disparity search it was measured with is kept (benchmarks/bench_stereo_check.py: the range).
    base = SGBMConfig(num_disparities=64)
    for name, cfg in [("sgbm_3way, 64 disp, block 5", base),
                      ("mode=sgbm", base.replace(mode="sgbm")),
                      ("lr_check_px=1", base.replace(lr_check_px=1.0)),
                      ("color=true", base.replace(color=True))]:
        times = []
        for _ in range(3):
            t = time.perf_counter()
            disp, valid = compute_disparity(left, right, cfg)
            times.append(time.perf_counter() - t)
        err = np.abs(disp - gt)
        bad_valid = np.mean(err[has_gt & valid] > 2)
        bad_all = np.mean(~(err[has_gt] <= 2))
        print(f"| {name} | {bad_valid:.4f} | {bad_all:.4f} | {valid[has_gt].mean():.3f} | {1000 * min(times):.0f} |")


def make_episodes(root: Path, n_episodes: int, n_frames: int) -> None:
    import json

    from flowkit.io.writers import write_video_pair
    from flowkit.testing.synthetic import SyntheticStereoSpec, calibration_dict, render_frames

    for i in range(n_episodes):
        spec = SyntheticStereoSpec(width=640, height=480, num_frames=n_frames, fps=30.0, fx_px=560.0,
                                   disparity_px=28.0, slope_u=0.01, shift_px_per_frame=1.0, seed=i)
        frames = render_frames(spec)
        d = root / f"ep{i}"
        write_video_pair(d, [f[0] for f in frames], [f[1] for f in frames], spec.fps)
        (d / "calibration.json").write_text(json.dumps(calibration_dict(spec)))


def micro(root: Path) -> None:
    from flowkit.calib.loaders import load_calibration
    from flowkit.calib.rectify import compute_rectification
    from flowkit.etl.stages.depth import depth_from_disparity
    from flowkit.etl.stages.disparity import SGBMConfig, compute_disparity, make_sgbm
    from flowkit.io import discover_episodes, open_source

    spec = discover_episodes(root / "ep0")[0]
    src = open_source(spec)
    rect = compute_rectification(load_calibration(root / "ep0" / "calibration.json"))
    cfg = SGBMConfig(num_disparities=64)
    matcher = make_sgbm(cfg)
    t_dec = t_rect = t_sgbm = t_depth = 0.0
    n = 0
    t = time.perf_counter()
    frames = []
    for f in src.frames():
        t1 = time.perf_counter()
        t_dec += t1 - t
        l, r = rect.rectify(f.left, f.right)
        t2 = time.perf_counter()
        t_rect += t2 - t1
        d, _ = compute_disparity(l, r, cfg, matcher=matcher)
        t3 = time.perf_counter()
        t_sgbm += t3 - t2
        depth_from_disparity(d, rect.fx_px, rect.baseline_m)
        t4 = time.perf_counter()
        t_depth += t4 - t3
        n += 1
        if n <= 30:
            frames.append((l, r))
        t = time.perf_counter()
    print(f"\n### Per-operation cost at 640x480 (one process, {cv2.getNumThreads()} OpenCV threads, {n} frames)\n")
    print("| operation | ms/frame | frames/s |")
    print("|---|---|---|")
    for name, s in [("decode both H.264 streams (PyAV)", t_dec), ("rectify (cv2.remap x2)", t_rect),
                    ("SGBM (sgbm_3way, 64 disparities)", t_sgbm), ("depth from disparity", t_depth)]:
        print(f"| {name} | {1000 * s / n:.2f} | {n / s:.0f} |")
    # Cached rectified frames vs re-decoding: read 30 pairs back from an .npy memmap after dropping it.
    tmp = root / "frames_cache.npy"
    arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(len(frames), 2, 480, 640, 3))
    for i, (l, r) in enumerate(frames):
        arr[i, 0], arr[i, 1] = l, r
    arr.flush()
    del arr
    t = time.perf_counter()
    arr = np.load(tmp, mmap_mode="r")
    s = 0
    for i in range(len(frames)):
        s += int(arr[i, 0, 0, 0, 0]) + int(np.asarray(arr[i]).sum() > 0)
    t_read = (time.perf_counter() - t) / len(frames)
    print(f"\nreading a cached rectified pair (page cache warm): {1000 * t_read:.2f} ms/frame; "
          f"decode + rectify: {1000 * (t_dec + t_rect) / n:.2f} ms/frame; cached pairs cost 1.84 MB/frame on disk")


def end_to_end(root: Path, n_frames: int, n_episodes: int) -> None:
    from flowkit.etl.runner import ExtractOptions, extract

    print(f"\n### `flowkit extract --until depth` end to end ({n_episodes} episodes x {n_frames} frames, 640x480, H.264)\n")
    print("| workers | wall s | stereo frames/s | rectify s | disparity s | depth s |")
    print("|---|---|---|---|---|---|")
    for workers in (1, 2):
        out = root / f"out_w{workers}"
        t = time.perf_counter()
        rep = extract(ExtractOptions(pipeline="stereo", input=root, out=out, workers=workers, until="depth"))
        wall = time.perf_counter() - t
        assert rep.ok, [e.error for e in rep.episodes]
        per = {}
        for e in rep.episodes:
            for s in e.stages:
                per[s.stage] = per.get(s.stage, 0.0) + s.seconds
        total = sum(e.num_frames for e in rep.episodes)
        print(f"| {workers} | {wall:.1f} | {total / wall:.1f} | {per.get('rectify', 0):.1f} | "
              f"{per.get('disparity', 0):.1f} | {per.get('depth', 0):.1f} |")
        shutil.rmtree(out.parent / f"{out.name}.flowkit-cache", ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--episodes", type=int, default=2)
    args = ap.parse_args()
    motorcycle()
    root = Path(tempfile.mkdtemp(prefix="flowkit-bench-"))
    try:
        make_episodes(root, args.episodes, args.frames)
        micro(root)
        end_to_end(root, args.frames, args.episodes)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
