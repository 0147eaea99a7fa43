"""`make demo`: record a small stereo sample, extract it, summarise it, and write a rerun recording.

The sample is recorded on the fly by flowkit's pybullet simulator when it is available (a short
`needle_pickup` demonstration at 320x240), else synthesised (a textured slanted plane with known
disparity). Everything lands under --out (default demo-output/).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rich.console import Console

console = Console()


def make_sample(videos: Path) -> str:
    """Write the sample episode(s) into ``videos``; returns a description."""
    if any(videos.glob("*/calibration.json")):
        return "existing sample"
    try:
        from flowkit.sim.record import RecordConfig, record  # the simulator (optional at this point)
    except ImportError:
        record = None
    if record is not None:
        cfg = RecordConfig(task="needle_pickup", robot="dvrk", episodes=1, out=videos, seed=0,
                           resolution=(320, 240))
        record(cfg)
        return "simulated needle_pickup demonstration (dvrk, 320x240)"
    from flowkit.io.writers import write_video_pair
    from flowkit.testing.synthetic import SyntheticStereoSpec, calibration_dict, render_frames
    import json

    spec = SyntheticStereoSpec(width=320, height=240, num_frames=30, fps=15.0, fx_px=280.0,
                               disparity_px=20.0, slope_u=0.02)
    frames = render_frames(spec)
    d = videos / "synthetic_plane"
    write_video_pair(d, [f[0] for f in frames], [f[1] for f in frames], spec.fps)
    (d / "calibration.json").write_text(json.dumps(calibration_dict(spec), indent=1))
    return "synthetic textured plane (320x240, 30 frames)"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("demo-output"))
    args = ap.parse_args()
    from flowkit.cli.progress import RichExtractProgress, summary_table
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.viz.inspect import inspect_path

    t0 = time.perf_counter()
    videos = args.out / "videos"
    videos.mkdir(parents=True, exist_ok=True)
    what = make_sample(videos)
    console.print(f"[bold]sample:[/] {what} in {videos}")
    opts = ExtractOptions(input=videos, out=args.out / "dataset", rerun_save=args.out / "demo.rrd")
    progress = RichExtractProgress(console)
    try:
        report = extract(opts, progress=progress)
    finally:
        progress.stop()
    console.print(summary_table(report))
    if not report.ok:
        for e in report.failed:
            console.print(f"[red]failed[/] {e.episode}: {e.error}")
        return 1
    summary = inspect_path(args.out / "dataset")
    if summary.table is not None:
        console.print(summary.table)
    console.print(f"stage cache: {report.cache_dir}")
    if report.dataset is not None:
        console.print(f"LeRobot dataset: {opts.out}")
    console.print(f"rerun recording: {report.rerun_path}  (open with: rerun {report.rerun_path})")
    console.print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
