"""The stereo check and the disparity search range (issue 13 §1) on the Middlebury pair and a close-range sim rig.

Run: .venv/bin/python benchmarks/bench_stereo_check.py [--frames 20] [--work /tmp/stereo-check]

1. Middlebury motorcycle (skimage.data.stereo_motorcycle, 741x500, its published calibration with the
   principal-point offset doffs = 31.1 px between the eyes): ``--pipeline stereo`` with the default range
   (30-200 mm, for endoscopes: this scene is 2-5 m away), with a working distance that fits the scene, with
   the old fixed 64 disparities, and with the eyes swapped and the right rows shifted by 3 px. Depth is
   compared with the ground-truth disparity's depth, Z = f B / (d + doffs).
2. A close-range simulated rig: needle_pickup at 640x480 with a 12 mm baseline (disparities 60-110 px,
   beyond the old 64), extracted with the default range and with 64 disparities, against the simulator's
   true depth on the object and tool pixels.
Prints markdown tables (copied into docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np

F_PX, CX, CY, DOFFS_PX, BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001


def _write_pair(folder: Path, left: np.ndarray, right: np.ndarray, calib: dict, frames: int = 2) -> None:
    for side, img in (("left", left), ("right", right)):
        (folder / side).mkdir(parents=True, exist_ok=True)
        for t in range(frames):
            cv2.imwrite(str(folder / side / f"frame_{t:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    (folder / "calibration.json").write_text(json.dumps(calib, indent=1))
    (folder / "fps.txt").write_text("10\n")


def _middlebury_calibration(w: int, h: int) -> dict:
    K_l = [[F_PX, 0.0, CX], [0.0, F_PX, CY], [0.0, 0.0, 1.0]]
    K_r = [[F_PX, 0.0, CX + DOFFS_PX], [0.0, F_PX, CY], [0.0, 0.0, 1.0]]
    return {"format": "flowkit.stereo_calibration", "version": 1, "image_size": [w, h],
            "left": {"K": K_l, "D": [0.0] * 5}, "right": {"K": K_r, "D": [0.0] * 5},
            "R": np.eye(3).tolist(), "T_m": [-BASELINE_M, 0.0, 0.0]}


def _extract(folder: Path, out: Path, overrides: tuple[str, ...] = ()):
    from flowkit.etl.cache import load_array
    from flowkit.etl.runner import ExtractOptions, extract

    shutil.rmtree(out, ignore_errors=True)
    shutil.rmtree(Path(f"{out}.flowkit-cache"), ignore_errors=True)
    r = extract(ExtractOptions(pipeline="stereo", input=folder, out=out, overrides=overrides, workers=1))
    (e,) = r.episodes
    if not e.ok:
        raise SystemExit(f"{folder}: {e.error}")
    metas = {s.stage: s.meta for s in e.stages}
    depth = load_array(r.cache_dir / "episodes" / e.episode / "depth" / "depth_m")
    return {**metas["disparity"], **metas.get("stereo_check", {})}, depth, e.warnings


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _short(warnings: list[str]) -> str:
    keys = [("nearer than the disparity search", "too near for the range"),
            ("farther than the disparity search", "too far for the range"), ("apart vertically", "rows off"), ("eyes look swapped", "swapped"),
            ("valid disparity", "valid collapsed"), ("rotates", "pose rotation"), ("baseline direction", "pose direction")]
    found = [name for key, name in keys if any(key in w for w in warnings)]
    return ", ".join(found) or "none"


def middlebury(work: Path) -> None:
    import skimage.data as skdata

    left, right, gt = skdata.stereo_motorcycle()
    h, w = left.shape[:2]
    calib = _middlebury_calibration(w, h)
    z_true_mm = np.where(np.isfinite(gt) & (gt > 0), 1000.0 * F_PX * BASELINE_M / (gt + DOFFS_PX), np.nan)
    truth = np.nanpercentile(z_true_mm[np.isfinite(z_true_mm)], [5, 50, 95])
    far = ("depth.max_depth_m=10",)  # the stereo pipeline drops depths beyond 2 m by default
    cases = [
        ("default range (30-200 mm)", left, right, far),
        ("working_distance_mm=[1500,8000]", left, right, ("disparity.working_distance_mm=[1500,8000]",) + far),
        ("num_disparities=64 (old default)", left, right, ("disparity.num_disparities=64",) + far),
        ("eyes swapped, [1500,8000]", right, left, ("disparity.working_distance_mm=[1500,8000]",) + far),
        ("right rows +3 px, [1500,8000]", left, np.roll(right, 3, axis=0),
         ("disparity.working_distance_mm=[1500,8000]",) + far),
    ]
    print("\n### Stereo check on Middlebury motorcycle (741x500; true depth p5/p50/p95 "
          f"{truth[0]:.0f}/{truth[1]:.0f}/{truth[2]:.0f} mm)\n")
    print("| case | search px | valid % | depth p50 mm (abs. error of median) | sparse disparity p5/p95 px "
          "| row residual p50 px | pose rot / dir deg | neg. disp. % | warnings |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, l, r, ov in cases:
        folder = work / "middlebury" / name.split(" ")[0].replace("=", "_").replace("[", "").replace(",", "_")
        shutil.rmtree(folder, ignore_errors=True)
        _write_pair(folder / "ep", l, r, calib)
        meta, depth, warnings = _extract(folder, work / "out-mb", ov)
        z = 1000.0 * depth[0]
        both = np.isfinite(z) & np.isfinite(z_true_mm)
        err = np.median(np.abs(z[both] - z_true_mm[both])) if both.any() else None
        lo, num = meta["min_disparity_px"], meta["num_disparities"]
        print(f"| {name} | {lo}-{lo + num - 1} | {100 * meta['valid_fraction']:.1f} | "
              f"{_fmt(meta['depth_mm_p50'], '.0f')} ({_fmt(err, '.0f')}) | "
              f"{_fmt(meta['disparity_px_p5'], '.1f')}/{_fmt(meta['disparity_px_p95'], '.1f')} | "
              f"{_fmt(meta['vertical_residual_px_median'])} | {_fmt(meta['rotation_error_deg'])}/"
              f"{_fmt(meta['translation_direction_error_deg'])} | {_fmt(100 * meta['negative_disparity_fraction'], '.0f')} "
              f"| {_short(warnings)} |")


def close_range_sim(work: Path, frames: int) -> None:
    from flowkit.sim.record import RecordConfig, record

    videos = work / "sim-close"
    if not (videos / "needle_pickup_dvrk_01000" / "gt" / "masks.npz").exists():
        shutil.rmtree(videos, ignore_errors=True)
        record(RecordConfig(task="needle_pickup", episodes=1, seed=1000, out=videos, resolution=(640, 480),
                            baseline_m=0.012, max_frames=frames))
    ep = videos / "needle_pickup_dvrk_01000"
    gt = np.load(ep / "gt" / "masks.npz")
    z_true_mm = 1000.0 * gt["depth_left_m"].astype(np.float32)
    scene = (gt["masks_object"] > 0) | (gt["masks_tools"] > 0)
    fb = 1000.0 * json.loads((ep / "calibration.json").read_text())["left"]["K"][0][0] * 0.012
    d_true = fb / z_true_mm[scene]
    print(f"\n### Close-range simulated rig (needle_pickup seed 1000, 640x480, 12 mm baseline, {frames} frames; "
          f"true disparity on object + tools p5/p50/p95 {np.percentile(d_true, 5):.0f}/{np.percentile(d_true, 50):.0f}/"
          f"{np.percentile(d_true, 95):.0f} px)\n")
    print("| range | search px | valid % (object + tools) | median abs. depth error mm | pixels off > 5 mm | "
          "valid px at the near edge % | sparse beyond range % | warnings |")
    print("|---|---|---|---|---|---|---|---|")
    for name, ov in [("default (30-200 mm from the calibration)", ()), ("num_disparities=64 (old default)",
                                                                         ("disparity.num_disparities=64",))]:
        meta, depth, warnings = _extract(videos, work / "out-sim", ov)
        z = 1000.0 * np.asarray(depth)
        ok = scene & np.isfinite(z)
        err = np.abs(z[ok] - z_true_mm[ok])
        lo, num = meta["min_disparity_px"], meta["num_disparities"]
        print(f"| {name} | {lo}-{lo + num - 1} | {100 * ok.sum() / scene.sum():.1f} | {np.median(err):.2f} | "
              f"{100 * np.mean(err > 5):.1f} % | {100 * meta['near_edge_fraction']:.1f} | "
              f"{_fmt(100 * meta.get('sparse_beyond_fraction', 0), '.1f')} | "
              f"{_short(warnings)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="frames of the close-range sim recording")
    ap.add_argument("--work", type=Path, default=Path("/tmp/stereo-check"))
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    middlebury(a.work)
    close_range_sim(a.work, a.frames)


if __name__ == "__main__":
    main()
