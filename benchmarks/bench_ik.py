"""IK solve time and accuracy of the robot adapters over random reachable targets.

    .venv/bin/python benchmarks/bench_ik.py [--n 500] [--seed 0]

dVRK: targets from FK of random joints inside the limits (closed-form RCM IK, seeded with zeros).
LapSurgie: targets with the shaft through the port near the home shaft (port-constrained instrument
placement + 7-DoF DLS, seeded with the previous random target's solution, and from the home posture).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "robots"))
from robot_samplers import sample_lapsurgie_targets, sample_psm_joints

from flowkit.robots import get_robot
from flowkit.robots.lapsurgie.kinematics_instrument import distance_point_to_line
from flowkit.robots.transforms import pose_error


def _report(label: str, times: list[float], pos: list[float], rot: list[float], fails: int, extra: str = "") -> None:
    t = np.array(times) * 1e3
    print(f"{label:<28} n={len(times) + fails:<5} fail={fails:<3} time ms: median {np.median(t):.3f} "
          f"p95 {np.percentile(t, 95):.3f} max {t.max():.3f} | pos err max {max(pos) * 1e3:.2e} mm | "
          f"rot err max {math.degrees(max(rot)):.2e} deg {extra}")


def bench_dvrk(n: int, rng: np.random.Generator) -> None:
    arm = get_robot("dvrk").arm("psm1")
    times, pos, rot, fails = [], [], [], 0
    for q in sample_psm_joints(rng, n):
        T = arm.forward_tip(q)
        t0 = time.perf_counter()
        r = arm.solve_ik(T, np.zeros(6))
        times.append(time.perf_counter() - t0)
        if not r.success:
            fails += 1
            continue
        pe, re = pose_error(T, arm.forward_tip(r.q))
        pos.append(pe)
        rot.append(re)
    _report("dvrk psm1 (closed form)", times, pos, rot, fails)


def bench_lapsurgie(n: int, rng: np.random.Generator, warm: bool) -> None:
    arm = get_robot("lapsurgie").arm("right")
    times, pos, rot, rcm, fails = [], [], [], [], 0
    for T in sample_lapsurgie_targets(arm, rng, n):
        seed = None if warm else arm._q_home
        t0 = time.perf_counter()
        r = arm.solve_ik(T, seed)
        times.append(time.perf_counter() - t0)
        if not r.success:
            fails += 1
            continue
        pe, re = pose_error(T, arm.forward_tip(r.q))
        pos.append(pe)
        rot.append(re)
        p, d = arm.shaft_axis_world(r.q)
        rcm.append(distance_point_to_line(arm.remote_center_world(), p, d))
        if warm:
            arm.set_joint_positions(r.q)
    label = "lapsurgie right (prev. seed)" if warm else "lapsurgie right (home seed)"
    _report(label, times, pos, rot, fails, f"| port dist max {max(rcm) * 1e3:.2e} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="targets per robot")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    bench_dvrk(args.n, rng)
    bench_lapsurgie(args.n, rng, warm=True)
    bench_lapsurgie(args.n, rng, warm=False)


if __name__ == "__main__":
    main()
