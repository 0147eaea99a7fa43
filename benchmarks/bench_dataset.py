"""Write throughput of the contact-flow dataset writer at 640x480, per video codec.

Measures, for each codec (LeRobot's default AV1 ``libsvtav1`` and H.264 ``h264``):

- ``encode``: LeRobot's ``encode_video_frames`` on one stream of PNG frames (frames/s, one stream);
- ``write``: a full :func:`flowkit.dataset.write_dataset` of one stereo episode (stereo frames/s,
  PNG writing + two encodes + parquet + meta + stage-and-swap commit), with PNG-then-encode and,
  where LeRobot supports it, ``streaming_encoding``.

Usage: ``python benchmarks/bench_dataset.py [--frames 60] [--out bench.json]``. Numbers are in
docs/dataset.md; they decide ``DatasetWriterConfig.vcodec``'s default.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flowkit.dataset.config import DatasetWriterConfig
from flowkit.dataset.episode import EpisodeArrays
from flowkit.dataset.writer import write_dataset

CODECS = ("libsvtav1", "h264")
HW = (480, 640)


def frames(T: int, hw=HW, seed: int = 0):
    """Textured frames with motion (a noise texture scrolling), closer to video than flat colour."""
    rng = np.random.default_rng(seed)
    h, w = hw
    texture = rng.integers(0, 255, size=(h, w + 4 * T, 3), dtype=np.uint8)
    texture = (
        (texture.astype(np.uint16) + np.roll(texture, 1, axis=0) + np.roll(texture, 1, axis=1)) // 3
    ).astype(np.uint8)
    for t in range(T):
        left = np.ascontiguousarray(texture[:, 4 * t : 4 * t + w])
        right = (
            np.ascontiguousarray(texture[:, 4 * t + 3 : 4 * t + 3 + w])
            if 4 * t + 3 + w <= texture.shape[1]
            else left
        )
        yield left, right


def episode(name: str, T: int, K: int = 64, N: int = 2048, H: int = 16, n_tools: int = 2) -> EpisodeArrays:
    rng = np.random.default_rng(1)
    q = np.cumsum(rng.normal(scale=1e-4, size=(T, K, 3)), axis=0).astype(np.float32)
    return EpisodeArrays(
        name=name,
        task="bench",
        fps=30,
        horizon=H,
        frames=frames(T),
        points_obj_m=rng.normal(scale=0.01, size=(T, N, 3)).astype(np.float32),
        count=np.full(T, N),
        queries_smooth_m=q,
        coverage=np.ones((T, K), bool),
        visibility=np.ones((T, K), bool),
        contact=rng.random((T, K)).astype(np.float32),
        jaw_midpoint_obj_m=rng.normal(size=(T, n_tools, 3)).astype(np.float32),
        jaw_closed=np.zeros((T, n_tools), bool),
        origin_world_m=np.zeros(3),
    )


def bench_encode(codec: str, T: int, tmp: Path) -> float:
    from lerobot.datasets.video_utils import encode_video_frames
    from PIL import Image

    img_dir = tmp / "png"
    img_dir.mkdir(exist_ok=True)
    for t, (left, _) in enumerate(frames(T)):
        Image.fromarray(left).save(img_dir / f"frame-{t:06d}.png", compress_level=1)
    start = time.perf_counter()
    encode_video_frames(img_dir, tmp / f"{codec}.mp4", fps=30, vcodec=codec, overwrite=True)
    return T / (time.perf_counter() - start)


def bench_write(codec: str, T: int, tmp: Path, streaming: bool) -> tuple[float, float]:
    root = tmp / f"ds_{codec}_{int(streaming)}"
    cfg = DatasetWriterConfig(vcodec=codec, streaming_encoding=streaming, video_backend="pyav")
    ep = episode("bench", T)
    start = time.perf_counter()
    write_dataset(root, "bench/ds", [replace(ep, frames=frames(T))], cfg)
    elapsed = time.perf_counter() - start
    size_mb = sum(p.stat().st_size for p in (root / "videos").rglob("*.mp4")) / 1e6
    shutil.rmtree(root)
    return T / elapsed, size_mb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    results = {"frames": args.frames, "image": f"{HW[1]}x{HW[0]}", "cpus": os.cpu_count(), "codecs": {}}
    with tempfile.TemporaryDirectory(prefix="flowkit_bench_") as tmp_s:
        tmp = Path(tmp_s)
        for codec in CODECS:
            row = {"encode_fps_one_stream": round(bench_encode(codec, args.frames, tmp), 1)}
            fps, size = bench_write(codec, args.frames, tmp, streaming=False)
            row["write_stereo_fps"], row["video_mb"] = round(fps, 1), round(size, 2)
            try:
                fps, _ = bench_write(codec, args.frames, tmp, streaming=True)
                row["write_stereo_fps_streaming"] = round(fps, 1)
            except Exception as exc:  # noqa: BLE001 - report, keep benchmarking
                row["write_stereo_fps_streaming"] = f"failed: {type(exc).__name__}: {exc}"
            results["codecs"][codec] = row
            print(codec, row, flush=True)
    print(json.dumps(results, indent=2))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
