"""Latency of one replanning step on the CPU, perception excluded: prediction + gating + Eqs. 10-11 fit.

A generator of the given preset (random weights: the latency does not depend on training) predicts K = 64 queries
over H = 16 steps from N = 1024-point clouds with 10 Euler steps at batch 1; the controller then gates (one arm
free, approaching) and tracks (one arm holding, replan_steps fits). All in this process, medians over --repeats.

    .venv/bin/python benchmarks/bench_deploy_latency.py [--config cpu_real] [--threads 2] [--repeats 30]

``--compare REV`` times only the prediction, of this working tree against ``flowkit/model`` as it was at git revision
REV (read with ``git show`` into a temporary package, same weights), interleaved A B B A ... in this process so
that a shared machine's load hits both alike; it prints both medians, their ratio and the largest difference of
the outputs.
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="cpu_real", help="train preset whose model section is timed")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--K", type=int, default=64)
    ap.add_argument("--N", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--compare", metavar="REV", default=None,
                    help="time predict against flowkit/model at this git revision (interleaved), then exit")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.compare:
        compare(a)
        return

    import dataclasses

    from flowkit.control.config import ControllerConfig
    from flowkit.control.controller import ArmObservation, ContactFlowController, ContactFlowPrediction
    from flowkit.model import ContactFlowGenerator, Normalization, Predictor
    from flowkit.train.config import load_preset

    mcfg = load_preset(a.config).model
    H = mcfg.horizon
    rng = np.random.default_rng(0)
    cloud = (rng.normal(size=(a.N, 3)) * 0.01).astype(np.float32)
    queries = cloud[: a.K].copy()

    def time_predict(model_cfg, count):
        torch.manual_seed(0)
        pred = Predictor(ContactFlowGenerator(model_cfg, Normalization()).eval())
        for _ in range(3):
            pred.predict(cloud, cloud, queries, steps=a.steps, seed=0, count_prev=count, count_now=count)
        out = []
        for i in range(a.repeats):
            t0 = time.perf_counter()
            pred.predict(cloud, cloud + 1e-4, queries, steps=a.steps, seed=i, count_prev=count, count_now=count)
            out.append(1000 * (time.perf_counter() - t0))
        return out

    t_pred = time_predict(mcfg, None)
    # The same model on a sparse cloud (a needle: ~100 real points, the rest repeat them), and with the plain
    # nearest-neighbour motion cue, interleaved in this process (ratios hold on a shared machine).
    t_sparse = time_predict(mcfg, 100)
    t_nearest = time_predict(dataclasses.replace(mcfg, motion_cue="nearest"), None)

    cfg = ControllerConfig()
    contact = np.zeros((a.K, H), np.float32)
    contact[:8] = 0.9
    flow = np.zeros((a.K, H, 3), np.float32)
    flow[:, :, 2] = 1e-3 * np.arange(1, H + 1)
    p = ContactFlowPrediction(queries_m=queries.astype(np.float64), flow_m=flow, contact=contact,
                              valid=np.ones(a.K, bool), cloud_m=cloud, object_kind="tissue")
    T = np.eye(4)
    T[:3, 3] = queries[0] + [0, 0, 0.02]
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    arm = ArmObservation(name="psm1", T_obj_tip=T, jaw_closed=False, jaw_length_m=0.01,
                         remote_center_obj_m=np.array([0.1, -0.06, 0.14]))
    t_gate, t_track = [], []
    for _ in range(a.repeats):
        ctl = ContactFlowController(cfg, ("psm1",))
        t0 = time.perf_counter()
        chunk = ctl.step(p, [arm])  # free: gating, clustering, orientation, approach
        t1 = time.perf_counter()
        grasp = chunk.waypoints["psm1"][-1].T_obj_tip
        held = ArmObservation(name="psm1", T_obj_tip=grasp, jaw_closed=True, jaw_length_m=0.01)
        t2 = time.perf_counter()
        ctl.step(p, [held])  # holding: support set and replan_steps weighted fits
        t3 = time.perf_counter()
        t_gate.append(1000 * (t1 - t0))
        t_track.append(1000 * (t3 - t2))
    med = lambda v: float(np.median(v))
    print(f"preset {a.config}: width {mcfg.width}, depth {mcfg.depth}; K={a.K} N={a.N} H={H} euler={a.steps} "
          f"batch 1, {a.threads} threads, median of {a.repeats}")
    print(f"  predict            {med(t_pred):7.1f} ms  (p90 {np.percentile(t_pred, 90):.1f}; motion cue {mcfg.motion_cue}, all {a.N} points real)")
    print(f"  predict, 100 real  {med(t_sparse):7.1f} ms  (a needle-like cloud)")
    print(f"  predict, nearest   {med(t_nearest):7.1f} ms  (motion_cue nearest, all real)")
    print(f"  gate + approach    {med(t_gate):7.1f} ms")
    print(f"  track (fits)       {med(t_track):7.1f} ms")
    print(f"  replanning step    {med(t_pred) + max(med(t_gate), med(t_track)):7.1f} ms  (predict + the slower controller step)")


def _model_package_at(rev: str, into: Path) -> ModuleType:
    """flowkit/model at git revision ``rev`` as the importable package ``flowkit_model_at_rev`` under ``into``."""
    root = Path(__file__).resolve().parents[1]
    git = lambda *args: subprocess.run(["git", *args], cwd=root, check=True, capture_output=True, text=True).stdout
    pkg = into / "flowkit_model_at_rev"
    pkg.mkdir()
    for path in git("ls-tree", "--name-only", rev, "flowkit/model/").split():
        if path.endswith(".py"):
            src = git("show", f"{rev}:{path}").replace("flowkit.model", "flowkit_model_at_rev")
            (pkg / Path(path).name).write_text(src)
    sys.path.insert(0, str(into))
    return importlib.import_module("flowkit_model_at_rev")


def compare(a: argparse.Namespace) -> None:
    """Median predict latency of this tree (B) against ``a.compare`` (A), interleaved, for the three cases of
    :func:`main` (all points real, 100 real, the nearest cue), and the largest output difference (same seed)."""
    import dataclasses
    import os
    import tempfile

    from flowkit.model import ContactFlowGenerator, Normalization, Predictor
    from flowkit.train.config import load_preset

    mcfg = load_preset(a.config).model
    rng = np.random.default_rng(0)
    cloud = (rng.normal(size=(a.N, 3)) * 0.01).astype(np.float32)
    queries = cloud[: a.K].copy()
    with tempfile.TemporaryDirectory() as tmp:
        ref = _model_package_at(a.compare, Path(tmp))
        print(f"preset {a.config}; K={a.K} N={a.N} H={mcfg.horizon} euler={a.steps} batch 1, {a.threads} threads, "
              f"median of {a.repeats} interleaved; A = flowkit/model at {a.compare}, B = this tree; "
              f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        for label, model_cfg, count in (("all real, aligned", mcfg, None), ("100 real, aligned", mcfg, 100),
                                        ("all real, nearest", dataclasses.replace(mcfg, motion_cue="nearest"), None)):
            torch.manual_seed(0)
            new = ContactFlowGenerator(model_cfg, Normalization()).eval()
            with torch.no_grad():  # random weights everywhere (no zero-initialised layer hides a difference)
                g = torch.Generator().manual_seed(1)
                for p in new.parameters():
                    p.add_(torch.randn(p.shape, generator=g) * 0.05)
            old = ref.ContactFlowGenerator(ref.ModelConfig.from_dict(model_cfg.to_dict()), ref.Normalization()).eval()
            old.load_state_dict(new.state_dict())
            preds = {"A": ref.Predictor(old), "B": Predictor(new)}
            times: dict[str, list[float]] = {"A": [], "B": []}
            outs: dict[str, list] = {"A": [], "B": []}
            for name in "AB":
                for _ in range(3):
                    preds[name].predict(cloud, cloud, queries, steps=a.steps, seed=0, count_prev=count, count_now=count)
            for i in range(a.repeats):
                for name in ("AB" if i % 2 == 0 else "BA"):
                    t0 = time.perf_counter()
                    out = preds[name].predict(cloud, cloud + 1e-4, queries, steps=a.steps, seed=i,
                                              count_prev=count, count_now=count)
                    times[name].append(1000 * (time.perf_counter() - t0))
                    outs[name].append(out)
            d_flow = max(float(np.abs(x[0] - y[0]).max()) for x, y in zip(outs["A"], outs["B"]))
            d_contact = max(float(np.abs(x[1] - y[1]).max()) for x, y in zip(outs["A"], outs["B"]))
            ma, mb = float(np.median(times["A"])), float(np.median(times["B"]))
            print(f"  {label:18s} A {ma:7.1f} ms  B {mb:7.1f} ms  B/A {mb / ma:.3f}  "
                  f"(p90 A {np.percentile(times['A'], 90):.1f}, B {np.percentile(times['B'], 90):.1f}); "
                  f"max |flow A - B| {d_flow:.1e} m, |contact A - B| {d_contact:.1e}")


if __name__ == "__main__":
    main()
