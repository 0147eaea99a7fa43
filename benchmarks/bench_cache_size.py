"""Stage-cache size per frame and extraction throughput, compressed chunks (.fkz) against plain .npy (issue 13 §5).

Run: .venv/bin/python benchmarks/bench_cache_size.py --videos /work/data/grade/videos640 --episodes 2 \
         --tasks needle_pickup single_reveal [--work /tmp/cache-size]

Each episode is extracted twice with the default pipeline in this process, one after the other: with the
default storage (image-sized per-frame arrays as zstd chunks) and with every array as ``.npy`` (the format
before). On a shared machine the throughput ratio of two runs drifts with the load, so the seconds spent
compressing and decompressing chunks are also timed inside the run (their share of its wall time is what the
chunks cost, whatever the load). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

CODEC_S = [0.0]


def _timed(fn):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            CODEC_S[0] += time.perf_counter() - t
    return wrapper


def _extract(episodes: list[Path], out: Path) -> tuple[float, int, dict[str, int]]:
    from flowkit.etl.runner import ExtractOptions, extract

    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(Path(f"{out}.flowkit-cache"), ignore_errors=True)
    t0 = time.perf_counter()
    frames, per_stage = 0, {}
    for ep in episodes:  # one at a time: the same work in both runs, no worker processes
        r = extract(ExtractOptions(input=ep, out=out, workers=1, write_dataset=False))
        (e,) = r.episodes
        if not e.ok:
            raise SystemExit(f"{ep}: {e.error}")
        frames += e.num_frames
        for stage_dir in (r.cache_dir / "episodes" / e.episode).iterdir():
            size = sum(p.stat().st_size for p in stage_dir.rglob("*") if p.is_file())
            per_stage[stage_dir.name] = per_stage.get(stage_dir.name, 0) + size
    return time.perf_counter() - t0, frames, per_stage


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=Path, required=True, help="folder of <task>/<episode>/ recordings")
    ap.add_argument("--tasks", nargs="+", default=["needle_pickup", "single_reveal"])
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task")
    ap.add_argument("--work", type=Path, default=Path("/tmp/cache-size"))
    a = ap.parse_args()

    from flowkit.etl import cache

    cache.ChunkedFrameFile._flush_chunk = _timed(cache.ChunkedFrameFile._flush_chunk)  # compress + write
    cache.ChunkedArray._chunk = _timed(cache.ChunkedArray._chunk)  # read + decompress (cached chunks: ~0)
    print("| task | episodes | frames | storage | cache MB per frame | largest stages (MB per frame) | "
          "extraction frames/s | ratio to .npy | chunk codec ms per frame (share of wall) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task in a.tasks:
        eps = sorted(p for p in (a.videos / task).iterdir() if p.is_dir())[: a.episodes]
        rows = {}
        for storage in ("npy", "fkz"):
            cache.COMPRESS_MIN_FRAME_ELEMENTS = 1 << 62 if storage == "npy" else 4096
            CODEC_S[0] = 0.0
            rows[storage] = (*_extract(eps, a.work / f"{task}-{storage}"), CODEC_S[0])
        cache.COMPRESS_MIN_FRAME_ELEMENTS = 4096
        for storage, (secs, frames, per_stage, codec_s) in rows.items():
            total = sum(per_stage.values())
            top = sorted(per_stage.items(), key=lambda kv: -kv[1])[:4]
            fps = frames / secs
            ratio = fps / (rows["npy"][1] / rows["npy"][0])
            label = ".npy (before)" if storage == "npy" else "zstd chunks .fkz (default)"
            print(f"| {task} | {len(eps)} | {frames} | {label} | {total / frames / 1e6:.3f} | "
                  + ", ".join(f"{k} {v / frames / 1e6:.3f}" for k, v in top)
                  + f" | {fps:.1f} | {ratio:.2f} | {1e3 * codec_s / frames:.1f} ({100 * codec_s / secs:.1f} %) |")


if __name__ == "__main__":
    main()
