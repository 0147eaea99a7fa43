"""The egomotion stage against the simulator's true camera poses (issue 13 §2).

Run: .venv/bin/python benchmarks/bench_egomotion.py --resolution 320x240 --frames 40 [--work /tmp/ego]
     [--motion 4,3,4]   (translation mm, rotation deg, period s of flowkit.sim.camera.CameraMotion)

Records one needle_pickup episode with a moving endoscope (once; reused), extracts it with
``--pipeline moving_camera`` up to the egomotion stage, and prints the per-frame rotation / translation error of
``T_cam0_camt_m`` against ``gt/camera_pose_world.npy`` as a markdown row.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--frames", type=int, default=40, help="frame cap of the recording (None: the whole episode)")
    ap.add_argument("--motion", default="4,3,4", help="translation_mm,rotation_deg,period_s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/ego"))
    a = ap.parse_args()

    from flowkit.etl.cache import load_array
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.etl.stages.egomotion import invert_pose, pose_error
    from flowkit.sim.camera import CameraMotion
    from flowkit.sim.record import RecordConfig, record

    w, h = (int(v) for v in a.resolution.split("x"))
    mm, deg, period = (float(v) for v in a.motion.split(","))
    videos = a.work / "videos"
    if not videos.exists():
        record(RecordConfig(task="needle_pickup", episodes=1, seed=a.seed, out=videos, resolution=(w, h),
                            max_frames=a.frames or None,
                            camera_motion=CameraMotion(translation_mm=mm, rotation_deg=deg, period_s=period)))
    rep = extract(ExtractOptions(input=videos, out=a.work / "ds", cache=a.work / "cache", pipeline="moving_camera",
                                 until="egomotion", workers=1))
    (e,) = rep.episodes
    if not e.ok:
        raise SystemExit(e.error)
    d = a.work / "cache" / "episodes" / e.episode / "egomotion"
    T = np.asarray(load_array(d / "T_cam0_camt_m"))
    valid = np.asarray(load_array(d / "valid")).astype(bool)
    gt = np.load(videos / e.episode / "gt" / "camera_pose_world.npy")
    truth = np.stack([invert_pose(gt[0]) @ g for g in gt])
    err = np.array([pose_error(p, q) for p, q in zip(T, truth)])  # (T, 2): degrees, mm
    size = np.array([pose_error(np.eye(4), q) for q in truth])
    print("| recording | frames | valid | true motion max (deg / mm) | rotation error median / max (deg) | "
          "translation error median / max (mm) |")
    print("|---|---|---|---|---|---|")
    print(f"| needle_pickup seed {a.seed}, {w}x{h}, motion {a.motion} | {len(T)} | {valid.mean():.2f} | "
          f"{size[:, 0].max():.2f} / {size[:, 1].max():.2f} | {np.median(err[:, 0]):.2f} / {err[:, 0].max():.2f} | "
          f"{np.median(err[:, 1]):.2f} / {err[:, 1].max():.2f} |")
    if e.warnings:
        print("\nwarnings: " + "; ".join(e.warnings))


if __name__ == "__main__":
    main()
