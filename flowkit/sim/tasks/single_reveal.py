"""``single_reveal``: one arm grasps the free edge of a tissue flap and folds it back to expose the liver."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from flowkit.sim import assets
from flowkit.sim.tasks._scene import add_tissue_bed
from flowkit.sim.tasks.base import (
    EpisodeContext,
    Outcome,
    Segment,
    Task,
    TaskScene,
    first_reachable,
    grasp_pose,
    register_task,
    translated,
    visible_fraction,
)
from flowkit.sim.world import SimWorld

#: Success when at least this fraction of the liver's unoccluded pixels is not covered by the flap.
REVEAL_FRACTION = 0.5
FLAP_NODES = (11, 11)
FLAP_SIZE_M = (0.075, 0.065)
#: When the fold point is out of reach: fractions of the fold motion (lifted edge -> fold point) tried next.
FOLD_FALLBACKS = (0.85, 0.7, 0.55)


@register_task
class SingleReveal(Task):
    """A textured intestine-like flap (soft sheet) lies over a rigid liver; its +y edge is attached."""

    name = "single_reveal"
    description = "Grasp the tissue flap and lift it to expose the liver underneath."
    deformable = True
    n_active_arms = 1

    def build(self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left) -> TaskScene:
        """Bed, liver (static ellipsoid) and flap (soft sheet, +y edge anchored to the bed)."""
        c = np.asarray(center_world_m, float)
        bed = add_tissue_bed(world, rng, c)
        radii = (0.028 + rng.uniform(-0.002, 0.002), 0.021 + rng.uniform(-0.002, 0.002), 0.009)
        liver_pos = c + np.array([rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004), 0.002])
        liver = world.add_mesh(assets.ellipsoid_obj(radii), liver_pos, texture=("liver", int(rng.integers(1 << 30))))
        liver_ref = render_seg_left() == liver  # before the flap exists: the liver's unoccluded pixels
        nx, ny = FLAP_NODES
        flap_pos = c + np.array([rng.uniform(-0.003, 0.003), rng.uniform(-0.003, 0.003), liver_pos[2] + radii[2] + 0.004])
        flap = world.add_soft_sheet(
            "flap", assets.sheet_obj(nx, ny, *FLAP_SIZE_M), flap_pos, texture=("intestine", int(rng.integers(1 << 30)))
        )
        hinge = [(ny - 1) * nx + i for i in range(nx)]  # last row: the +y edge
        world.anchor_nodes_to_body(flap.body_id, hinge, bed)
        free_edge = list(range(nx))  # first row: the -y edge
        return TaskScene(
            object=flap, center_world_m=c.copy(),
            extra={"bed": bed, "liver": liver, "liver_ref": liver_ref, "free_edge": free_edge, "hinge": hinge},
        )

    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Approach the free edge, pinch it, lift and fold it back over the hinge."""
        arm_name = ctx.active_arms[0]
        arm = ctx.arms[arm_name]
        rng = ctx.rng
        speed = rng.uniform(0.85, 1.2)
        nodes = ctx.world.soft_nodes(ctx.scene.object.body_id)
        edge = nodes[ctx.scene.extra["free_edge"]]
        k = int(np.clip(len(edge) // 2 + rng.integers(-2, 3), 1, len(edge) - 2))
        target = edge[k] + np.array([0.0, 0.003, 0.0])  # just inside the edge
        hinge_dir = edge[k + 1] - edge[k - 1]
        hinge = nodes[ctx.scene.extra["hinge"]].mean(axis=0)
        lift = rng.uniform(0.025, 0.035)
        fold = np.array([target[0], hinge[1] - rng.uniform(0.0, 0.012), hinge[2] + rng.uniform(0.03, 0.04)])

        def plan_for(fold_point: np.ndarray):
            def plan(h: np.ndarray) -> list[np.ndarray]:
                T = grasp_pose(arm, target, h)
                return [translated(T, (0.0, 0.0, 0.02)), T, translated(T, (0.0, 0.0, lift)),
                        translated(T, fold_point - target)]
            return plan

        # Fold as far back over the hinge as the arm reaches: the drawn fold point first, then pulled back
        # toward the lifted edge in steps (LapSurgie's arms run out of reach high above the hinge).
        lifted = target + np.array([0.0, 0.0, lift])
        folds = [fold] + [lifted + a * (fold - lifted) for a in FOLD_FALLBACKS]
        hinge_choice, k_fold = first_reachable(arm, hinge_dir, [plan_for(q) for q in folds])
        fold = folds[k_fold]
        T_grasp = grasp_pose(arm, target, hinge_choice)
        T_pre = translated(T_grasp, (0.0, 0.0, 0.02))
        yield Segment(duration_s=1.0 * speed, targets={arm_name: T_pre}, jaw={arm_name: "open"}, label="approach")
        yield Segment(duration_s=0.6 * speed, targets={arm_name: T_grasp}, label="descend")
        if ctx.mode != "no_close":
            yield Segment(duration_s=0.3, jaw={arm_name: "close"}, label="grasp")
        else:
            yield Segment(duration_s=0.3, label="grasp")
        yield Segment(duration_s=0.8 * speed, targets={arm_name: translated(T_grasp, (0.0, 0.0, lift))}, label="lift")
        yield Segment(duration_s=1.5 * speed, targets={arm_name: translated(T_grasp, fold - target)}, label="retract")
        yield Segment(duration_s=0.6, label="hold")

    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Liver exposed: >= REVEAL_FRACTION of its reference pixels are not covered by the flap."""
        ref = ctx.scene.extra["liver_ref"]
        seg = ctx.render_seg_left()
        frac = visible_fraction(seg, ref, [ctx.scene.object.body_id])
        ok = frac >= REVEAL_FRACTION
        return Outcome(success=ok, reason=f"liver {100 * frac:.0f}% exposed (need {100 * REVEAL_FRACTION:.0f}%)")
