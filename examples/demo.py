"""`make demo`: record a small stereo sample, extract it, summarise it, and write a rerun recording.

The sample is recorded on the fly by flowkit's pybullet simulator (a short `needle_pickup`
demonstration at 320x240, with its calibration and frame-0 prompts). Everything lands under --out
(default demo-output/).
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
    from flowkit.sim.record import RecordConfig, record

    record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=1, out=videos, seed=0, resolution=(320, 240)))
    return "simulated needle_pickup demonstration (dvrk, 320x240)"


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
