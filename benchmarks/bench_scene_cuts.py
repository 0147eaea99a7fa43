"""Scene-cut detection (issue 13 §4): false cuts on real-motion recordings and the margins to the thresholds.

Run: .venv/bin/python benchmarks/bench_scene_cuts.py DIR [DIR ...]   (folders of recordings, searched at any depth)

For every recording: the number of frames flagged as cuts with the default thresholds, the lowest
consecutive-frame thumbnail correlation and the largest histogram distance seen (flowkit.io.cuts). Prints a
markdown table per folder and a line with synthetic true cuts (two scenes joined) for the other side.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np


def measures(frames: list[np.ndarray]) -> tuple[float, float]:
    from flowkit.io.cuts import _signature

    sigs = [_signature(f) for f in frames]
    corr = [float(a[0] @ b[0] / max(np.linalg.norm(a[0]) * np.linalg.norm(b[0]), 1e-6)) for a, b in zip(sigs, sigs[1:])]
    dist = [float(cv2.compareHist(a[1], b[1], cv2.HISTCMP_BHATTACHARYYA)) for a, b in zip(sigs, sigs[1:])]
    return min(corr, default=1.0), max(dist, default=0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    a = ap.parse_args()

    from flowkit.io import open_source, scan_episodes
    from flowkit.io.cuts import scene_cuts
    from flowkit.testing.synthetic import SyntheticStereoSpec, render_frames

    print("| recordings | episodes | frames | false cuts | lowest correlation | largest histogram distance | ms per frame |")
    print("|---|---|---|---|---|---|---|")
    for folder in a.folders:
        specs, _ = scan_episodes(folder)
        n_frames = n_cuts = 0
        low, high = 1.0, 0.0
        t0 = time.perf_counter()
        for spec in specs:
            frames = [f.left for f in open_source(spec).frames()]
            n_frames += len(frames)
            n_cuts += len(scene_cuts(frames))
            c, d = measures(frames)
            low, high = min(low, c), max(high, d)
        ms = 1e3 * (time.perf_counter() - t0) / max(n_frames, 1)
        print(f"| {folder} | {len(specs)} | {n_frames} | {n_cuts} | {low:.3f} | {high:.3f} | {ms:.1f} (with decoding) |")
    joined = []
    for seed in range(10):
        x = [f for f, _ in render_frames(SyntheticStereoSpec(width=160, height=120, num_frames=3, seed=seed))]
        y = [f for f, _ in render_frames(SyntheticStereoSpec(width=160, height=120, num_frames=3, seed=seed + 100))]
        joined.append(len(scene_cuts(x + y)) == 1 and scene_cuts(x + y)[0].frame == 3)
    print(f"\nsynthetic true cuts (two textures joined at frame 3, 10 pairs): {sum(joined)}/10 found at the join")


if __name__ == "__main__":
    main()
