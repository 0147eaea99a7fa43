"""Rerun view of closed-loop rollouts (``flowkit deploy --save rollouts.rrd``).

Entity tree per rollout ``rollouts/seed_<S>`` (timeline ``frame`` = recorded frame at each replanning), all in the
world frame, metres (the object frame is the world translated to ``origin``; shown as ``.../object``):

- ``.../object/queries``: queries q_t coloured by their predicted contact at h = 1 (blue 0 -> red 1);
- ``.../object/flow``: predicted flow arrows q_t -> q_t + flow_h for every h, coloured by c_{t+h};
- ``.../object/clusters/<arm>``: each arm's support cluster and ``.../grasp/<arm>`` its grasp point;
- ``.../arms/<arm>/commanded`` and ``.../reached``: the chunk's commanded tip positions and the tip reached;
- ``.../events``: jaw commands, grasps, slips and the outcome as text.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flowkit.viz.dataset import contact_colors
from flowkit.viz.rr import close, open_recording


def save_rollouts(results: list, path: Path) -> Path:
    """Write the rollouts (with their per-step logs) to one .rrd file; returns its path."""
    rec, out = open_recording("deploy", save=Path(path))
    for res in results:
        base = f"rollouts/seed_{res.seed}"
        for step in res.steps:
            rec.frame(step.frame)
            q = np.asarray(step.queries_obj_m)
            origin = np.asarray(step.origin_world_m, dtype=np.float64)
            c = np.asarray(step.contact)
            rec.log(f"{base}/object/queries", rec.Points3D(q + origin, colors=contact_colors(c[:, 0]), radii=0.0006))
            flow = np.asarray(step.flow_obj_m)
            H = c.shape[1]
            starts = np.repeat(q[:, None], H, axis=1) + origin
            rec.log(f"{base}/object/flow", rec.Arrows3D(origins=starts.reshape(-1, 3), vectors=flow.reshape(-1, 3),
                                                       colors=contact_colors(c).reshape(-1, 3), radii=0.0002))
            for arm, d in step.decisions.items():
                idx = np.asarray(d.support, dtype=np.int64)
                if idx.size:
                    rec.log(f"{base}/object/clusters/{arm}", rec.Points3D(q[idx] + origin, radii=0.0009))
                gp = d.grasp_point_m
                if gp is not None:
                    rec.log(f"{base}/object/grasp/{arm}", rec.Points3D([np.asarray(gp) + origin], radii=0.0015,
                                                                      colors=[255, 220, 0]))
                rec.log(f"{base}/arms/{arm}/mode", rec.TextLog(f"{d.action} -> {d.mode_after}"))
            for arm, T in step.commanded_world.items():
                rec.log(f"{base}/arms/{arm}/commanded", rec.LineStrips3D([np.asarray(T)[:, :3, 3]], radii=0.0003))
            for arm, T in step.reached_world.items():
                rec.log(f"{base}/arms/{arm}/reached", rec.Points3D([np.asarray(T)[:3, 3]], radii=0.001,
                                                                  colors=[40, 200, 60]))
        for e in res.events:
            rec.set_time("sim_time", duration=float(e.t_s))
            rec.log(f"{base}/events", rec.TextLog(f"{e.arm}: {e.kind} {e.detail}".strip()))
        rec.log(f"{base}/outcome", rec.TextLog("success" if res.success else f"failure: {res.reason} ({res.detail})"),
                static=True)
    close(rec)
    return out
