"""Extraction throughput per stage at the recordings' resolution, and mask quality against gt/.

Run: .venv/bin/python benchmarks/bench_throughput.py RECORDING [RECORDING ...] [--set stage.field=value ...]
     [--workers N] [--threads N] [--cache DIR] [--no-iou] [--profile STAGE] [--stage-cpu STAGES [--repeat N]]

Each RECORDING is one episode folder written by ``flowkit sim record`` (or any input ``flowkit extract``
accepts; mask IoU needs the simulator's ``gt/masks.npz``). Every stage is recomputed (``force``) into a
fresh cache; the LeRobot dataset is not written (it is benchmarked by bench_dataset.py). Printed:

- per stage and episode: milliseconds per stereo frame (the runner's per-stage wall time, which includes
  decoding and rectifying the frames the stage reads, loading its inputs and writing + hashing its cache
  entry), and the end-to-end stereo frames/s of the whole episode (``run_episode`` wall time: opening the
  recording, every stage, cache lookups); then the same per stage in CPU milliseconds of this process
  (all threads), which a busy machine inflates much less than wall time; the load average is printed;
- mask quality: mean over frames of the IoU of ``object_mask`` and of each tool's bit of ``tool_mask``
  against ``gt/masks.npz`` (``masks_object``; ``masks_tools == a + 1`` for arm ``a``, prompt order), the
  ground truth warped into the rectified left image with the rectification's remap (nearest). Frames
  where both masks are empty count as IoU 1.

``--profile STAGE`` re-runs that stage alone under cProfile (inputs from the cache) and prints the top
functions by cumulative time.

``--stage-cpu STAGE[,STAGE...]`` then measures each frame stage's own compute per episode: the frames
decoded and rectified once into memory and its inputs loaded from the cache beforehand, the stage run
``--repeat`` times (default 3), the smallest CPU time per frame printed (no decoding, no cache writes; the
minimum is the figure least disturbed by other load), with a check that the output equals the cache
entry just written. Run with ``PYTHONPATH`` pointing at another checkout to compare code versions.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def mask_iou(rec_dir: Path, cache_dir: Path) -> dict[str, float] | None:
    """Mean per-frame IoU of the extracted object and tool masks against gt/ (None without gt)."""
    from flowkit.calib.loaders import load_calibration
    from flowkit.calib.rectify import compute_rectification
    from flowkit.etl.cache import StageCache

    gt_path = rec_dir / "gt" / "masks.npz"
    if not gt_path.exists():
        return None
    entry, _ = StageCache(cache_dir).lookup(rec_dir.name, "masks", verify="size")
    if entry is None:
        return None
    rect_entry, _ = StageCache(cache_dir).lookup(rec_dir.name, "rectify", verify="size")
    alpha = float(rect_entry.manifest["config"]["alpha"]) if rect_entry is not None else 0.0
    calib_files = [p for p in rec_dir.iterdir() if p.name.startswith("calibration")]
    rect = compute_rectification(load_calibration(calib_files[0]), alpha=alpha)
    gt = np.load(gt_path)
    gt_obj, gt_tools = gt["masks_object"], gt["masks_tools"]
    obj = entry.load("object_mask")
    tools = entry.load("tool_mask")
    n_tools = int(max(gt_tools.max(), 0))
    ious: dict[str, list[float]] = {"object": []} | {f"tool{a}": [] for a in range(n_tools)}
    for t in range(obj.shape[0]):
        g_obj = cv2.remap(gt_obj[t], *rect.map_left, interpolation=cv2.INTER_NEAREST) > 0
        g_tl = cv2.remap(gt_tools[t], *rect.map_left, interpolation=cv2.INTER_NEAREST)
        ious["object"].append(_iou(obj[t] > 0, g_obj))
        for a in range(n_tools):
            ious[f"tool{a}"].append(_iou((tools[t] >> a) & 1 > 0, g_tl == a + 1))
    return {k: float(np.mean(v)) for k, v in ious.items()}


def profile_stage(opts, stage: str, top: int = 25) -> None:
    """Re-run ``stage`` (inputs cached) under cProfile and print the top functions."""
    import dataclasses

    from flowkit.etl.runner import extract

    prof = cProfile.Profile()
    prof.enable()
    extract(dataclasses.replace(opts, force=False, from_stage=stage, until=stage))
    prof.disable()
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(top)
    print(s.getvalue())


def stage_cpu(recording: Path, stage_name: str, cache_dir: Path, repeat: int,
              overrides: tuple[str, ...] = ()) -> tuple[float, bool]:
    """Min over ``repeat`` runs of ``stage_name``'s CPU ms per frame on in-memory frames and cached inputs
    (the pipeline with ``overrides``, as the extraction used), and whether its output equals the cache entry."""
    from flowkit.calib.rectify import compute_rectification
    from flowkit.etl.cache import StageCache
    from flowkit.etl.context import EpisodeContext
    from flowkit.etl.pipeline import load_pipeline
    from flowkit.etl.runner import ExtractOptions, _calibration_for, _FrameFeeder, _prompts_for
    from flowkit.etl.stage import FrameStage
    from flowkit.io import discover_episodes, open_source

    pipe = load_pipeline("default", overrides)
    spec = discover_episodes(recording)[0]
    source = open_source(spec)
    calib = _calibration_for(source, ExtractOptions(input=recording, out=cache_dir / "unused"))
    i = pipe.index(stage_name)
    alpha = float(pipe.stages[pipe.index("rectify")].config.alpha) if "rectify" in pipe.stage_names else 0.0
    rect = compute_rectification(calib, alpha=alpha)
    prompts, _ = _prompts_for(source, spec.name)
    w, h = source.image_size
    ctx = EpisodeContext(episode=spec.name, num_frames=len(source), fps=float(source.fps), image_size=(w, h),
                         calibration=calib, rect=rect, prompts=prompts, meta={})
    sp = pipe.stages[i]
    if not issubclass(sp.cls, FrameStage):
        raise SystemExit(f"--stage-cpu: {stage_name} is not a frame stage")
    cache = StageCache(cache_dir)
    reads = list(sp.cls.inputs) + [n for n in sp.cls.optional_inputs if n in pipe.stage_names[:i]]
    inputs, per_frame = {}, {}
    for n in reads:
        if n in ("frames", "prompts"):
            continue
        entry, _ = cache.lookup(spec.name, n, verify="size")
        inputs[n] = {k: np.asarray(v) for k, v in entry.load_all().items()}
        for a in entry.manifest.get("per_frame", []):
            per_frame[f"{n}.{a}"] = inputs[n][a]
    feeder = _FrameFeeder(source, rect, len(source), None, memory_bytes=1 << 40)
    for _ in feeder.frames({}, want_images=True):  # decode + rectify once, kept in memory
        pass
    want_images = "frames" in reads and sp.build().reads_frames()
    best, outs = float("inf"), []
    for _ in range(repeat):
        stage = sp.build()
        items = list(feeder.frames(per_frame, want_images=want_images))
        t0 = time.process_time()
        outs = list(stage.process_frames(ctx, inputs, iter(items)))
        stage.finalize(ctx)
        best = min(best, time.process_time() - t0)
    ref, _ = cache.lookup(spec.name, stage_name, verify="size")
    same = ref is not None and all(
        np.array_equal(np.stack([o[k] for o in outs]), ref.load(k), equal_nan=ref.load(k).dtype.kind == "f")
        for k in outs[0])
    return 1000 * best / len(source), same


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="stage.field=value")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="OpenCV/OpenMP threads per process")
    ap.add_argument("--cache", type=Path, default=None, help="cache folder (default: a temporary one)")
    ap.add_argument("--no-iou", action="store_true")
    ap.add_argument("--profile", default=None, help="profile this stage afterwards")
    ap.add_argument("--stage-cpu", default=None, help="frame stages (comma-separated) to time in memory afterwards")
    ap.add_argument("--repeat", type=int, default=3, help="--stage-cpu runs per stage and episode (minimum kept)")
    args = ap.parse_args()

    from flowkit.etl.runner import ExtractOptions, extract

    tmp = Path(tempfile.mkdtemp(prefix="flowkit-bench-tp-"))
    cache = args.cache or tmp / "cache"
    # A folder holding only links to the recordings, so that one extract call sees them all as episodes.
    inp = tmp / "input"
    inp.mkdir()
    for r in args.recordings:
        (inp / r.name).symlink_to(r.absolute())
    opts = ExtractOptions(input=inp if len(args.recordings) > 1 else args.recordings[0], out=tmp / "out",
                          cache=cache, overrides=tuple(args.overrides), force=True, workers=args.workers,
                          threads=args.threads, write_dataset=False)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    report = extract(opts)
    wall = time.perf_counter() - t0
    stages = [s.stage for s in report.episodes[0].stages] if report.episodes else []
    print(f"\noverrides: {' '.join(args.overrides) or '(none)'}; workers {args.workers}; threads per process "
          f"{args.threads or 'default'} (cv2 here: {cv2.getNumThreads()})\n")
    print("| episode | frames | " + " | ".join(stages) + " | sum of stages | end-to-end fps |")
    print("|---|---|" + "---|" * len(stages) + "---|---|")
    total_frames = 0
    for ep in report.episodes:
        if not ep.ok:
            print(f"| {ep.episode} | FAILED: {ep.error} |")
            continue
        total_frames += ep.num_frames
        ms = {s.stage: 1000 * s.seconds / ep.num_frames for s in ep.stages}
        cells = " | ".join(f"{ms.get(s, 0.0):.1f}" for s in stages)
        print(f"| {ep.episode} | {ep.num_frames} | {cells} | {sum(ms.values()):.1f} ms | "
              f"{ep.num_frames / ep.seconds:.1f} |")
    print(f"\nall episodes: {total_frames} frames in {wall:.1f} s wall = {total_frames / wall:.1f} stereo frames/s; "
          f"load average before/after {load0:.1f}/{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("\nCPU ms per frame (this process, all threads; less sensitive than wall time to other load):\n")
    print("| episode | " + " | ".join(stages) + " | sum | frames per CPU-second |")
    print("|---|" + "---|" * len(stages) + "---|---|")
    for ep in report.episodes:
        if ep.ok:
            ms = {s.stage: 1000 * s.cpu_seconds / ep.num_frames for s in ep.stages}
            cells = " | ".join(f"{ms.get(s, 0.0):.1f}" for s in stages)
            print(f"| {ep.episode} | {cells} | {sum(ms.values()):.1f} ms | {1000 / max(sum(ms.values()), 1e-9):.1f} |")
    if not args.no_iou:
        print("\n| episode | object IoU | tool IoU (per tool) |\n|---|---|---|")
        for r in args.recordings:
            res = mask_iou(r, cache)
            if res is None:
                print(f"| {r.name} | n/a (no gt/masks.npz) | |")
                continue
            tools = ", ".join(f"{v:.3f}" for k, v in res.items() if k != "object")
            print(f"| {r.name} | {res['object']:.3f} | {tools} |")
    if args.stage_cpu:
        names = args.stage_cpu.split(",")
        print(f"\nStage compute alone, min CPU ms per frame over {args.repeat} runs (frames and inputs in memory; "
              f"load average {os.getloadavg()[0]:.1f}):\n")
        print("| episode | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
        for r in args.recordings:
            cells = []
            for name in names:
                ms, same = stage_cpu(r.absolute(), name, cache, args.repeat, tuple(args.overrides))
                cells.append(f"{ms:.2f}" + ("" if same else " (output differs from the extraction's!)"))
            print(f"| {r.name} | " + " | ".join(cells) + " |")
    if args.profile:
        profile_stage(opts, args.profile)
    if args.cache is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
