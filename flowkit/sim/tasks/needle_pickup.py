"""``needle_pickup``: one arm grasps a curved suture needle lying on tissue and carries it to a target."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from flowkit.sim.tasks._scene import (
    add_needle,
    add_target_marker,
    add_tissue_bed,
    needle_centroid,
    needle_frame_at,
)
from flowkit.sim.tasks.base import (
    EpisodeContext,
    Outcome,
    Segment,
    Task,
    TaskScene,
    grasp_pose,
    reachable_hinge,
    register_task,
    translated,
)
from flowkit.sim.world import SimWorld

#: Success: needle centroid within this of the target, held, and still (below HOLD_SPEED) for HOLD_S.
TARGET_TOLERANCE_M = 0.006
HOLD_S = 0.4
HOLD_MAX_DRIFT_M = 0.0015
TARGET_HEIGHT_M = 0.025
#: Goal of the needle centroid relative to its initial centroid (world axes; z is replaced by TARGET_HEIGHT_M above
#: the bed), metres. The same in every episode, so the goal is observable in the canonical object frame.
TARGET_OFFSET_M = (0.017, 0.0, 0.0)


def held_stably(ctx: EpisodeContext, arm_name: str, fps: float) -> tuple[bool, str]:
    """True when ``arm_name`` holds the needle and it moved < HOLD_MAX_DRIFT_M over the last HOLD_S."""
    g = ctx.graspers[arm_name]
    if g.holding != "needle":
        return False, f"{arm_name} does not hold the needle"
    n = max(round(HOLD_S * fps), 2)
    hist = ctx.object_history_world_m[-n:]
    if len(hist) < 2:
        return False, "episode too short to judge a stable hold"
    drift = max(float(np.max(np.linalg.norm(h - hist[-1], axis=1))) for h in hist)
    if drift > HOLD_MAX_DRIFT_M:
        return False, f"needle moved {1000 * drift:.1f} mm during the final hold (max {1000 * HOLD_MAX_DRIFT_M:.1f})"
    return True, ""


@register_task
class NeedlePickup(Task):
    """A needle lies flat on the tissue bed; a green disc marks the target below the goal point."""

    name = "needle_pickup"
    description = "Pick up the suture needle and carry it to the green target."
    deformable = False
    n_active_arms = 1

    def build(self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left) -> TaskScene:
        """Bed, needle at a random pose, target marker."""
        c = np.asarray(center_world_m, float)
        bed = add_tissue_bed(world, rng, c)
        yaw = rng.uniform(-np.pi, np.pi)
        # Place the arc centre so that the needle's centroid lands near the scene centre.
        pos = c + np.array([rng.uniform(-0.012, 0.012) - 0.008, rng.uniform(-0.01, 0.01), 0.0])
        pos[2] = c[2] + 0.0008
        needle = add_needle(world, rng, pos, yaw)
        # The goal is fixed relative to where the needle lies (TARGET_OFFSET_M from its initial centroid): in the
        # canonical object frame (world orientation, origin at the initial object centroid) it is the same point
        # in every episode, so an object-centric policy can observe it (docs/sim.md, "Goals a policy can see").
        # The two draws the earlier random target used are kept so the rest of each seed's stream is unchanged.
        rng.uniform(0.012, 0.022), rng.uniform(-0.015, 0.015)
        target = needle_centroid(world, needle) + np.asarray(TARGET_OFFSET_M)
        target[2] = c[2] + TARGET_HEIGHT_M
        marker = add_target_marker(world, (target[0], target[1], c[2] + 0.0002))
        return TaskScene(object=needle, center_world_m=c.copy(),
                         extra={"bed": bed, "marker": marker, "target_world_m": target})

    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Grasp at s in [0.25, 0.45] across the wire, lift, carry the centroid onto the target, hold."""
        yield from pickup_segments(ctx, ctx.active_arms[0], ctx.rng.uniform(0.25, 0.45),
                                   close=ctx.mode != "no_close", carry_to_world_m=ctx.scene.extra["target_world_m"])
        arm_name = ctx.active_arms[0]
        arm = ctx.arms[arm_name]
        needle = ctx.scene.object
        delta = ctx.scene.extra["target_world_m"] - needle_centroid(ctx.world, needle)
        yield Segment(duration_s=1.4 * ctx.rng.uniform(0.85, 1.2), targets={arm_name: translated(arm.tip_pose(), delta)},
                      label="carry")
        yield Segment(duration_s=HOLD_S + 0.3, label="hold")

    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Held by the arm, still, and the needle centroid within TARGET_TOLERANCE_M of the target."""
        ok, why = held_stably(ctx, ctx.active_arms[0], ctx.fps)
        if not ok:
            return Outcome(success=False, reason=why)
        err = float(np.linalg.norm(needle_centroid(ctx.world, ctx.scene.object) - ctx.scene.extra["target_world_m"]))
        if err > TARGET_TOLERANCE_M:
            return Outcome(success=False, reason=f"needle {1000 * err:.1f} mm from the target (max {1000 * TARGET_TOLERANCE_M:.0f})")
        return Outcome(success=True, reason=f"needle held {1000 * err:.1f} mm from the target")


def pickup_segments(
    ctx: EpisodeContext, arm_name: str, s: float, *, close: bool, carry_to_world_m: np.ndarray | None = None
) -> Iterator[Segment]:
    """Approach the needle at arc parameter ``s`` with open jaws, descend, close, lift 2-3 cm.

    ``carry_to_world_m``: where the needle centroid goes next (the caller's carry segment); the jaw hinge
    (along the needle or against it) is chosen so that the arm can follow the whole plan to there.
    """
    arm = ctx.arms[arm_name]
    rng = ctx.rng
    speed = rng.uniform(0.85, 1.2)
    pt, tangent = needle_frame_at(ctx.world, ctx.scene.object, s)
    lift = rng.uniform(0.02, 0.03)
    centroid = needle_centroid(ctx.world, ctx.scene.object)

    def plan(hinge: np.ndarray) -> list[np.ndarray]:
        T = grasp_pose(arm, pt, hinge)
        waypoints = [translated(T, (0, 0, 0.02)), T, translated(T, (0, 0, lift))]
        if carry_to_world_m is not None:
            waypoints.append(translated(T, np.asarray(carry_to_world_m) - centroid))
        return waypoints

    T_grasp = grasp_pose(arm, pt, reachable_hinge(arm, tangent, plan))
    yield Segment(duration_s=1.0 * speed, targets={arm_name: translated(T_grasp, (0, 0, 0.02))},
                  jaw={arm_name: "open"}, label="approach")
    yield Segment(duration_s=0.6 * speed, targets={arm_name: T_grasp}, label="descend")
    yield Segment(duration_s=0.3, jaw={arm_name: "close"} if close else {}, label="grasp")
    yield Segment(duration_s=0.7 * speed, targets={arm_name: translated(T_grasp, (0, 0, lift))}, label="lift")
