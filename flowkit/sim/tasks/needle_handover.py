"""``needle_handover``: arm 1 picks the needle up and presents it, arm 2 grasps it in the required region
along the arc, arm 1 releases."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from flowkit.sim.tasks._scene import needle_centroid, needle_frame_at
from flowkit.sim.tasks.base import (
    EpisodeContext,
    Outcome,
    Segment,
    TaskScene,
    grasp_pose,
    reachable_hinge,
    register_task,
    translated,
)
from flowkit.sim.tasks.needle_pickup import NeedlePickup, held_stably, pickup_segments
from flowkit.sim.world import SimWorld

#: Arc-parameter region (tail 0, tip 1) where arm 2 must hold the needle for subsequent suturing.
RECEIVE_REGION = (0.6, 0.9)


@register_task
class NeedleHandover(NeedlePickup):
    """Same scene as ``needle_pickup`` (no target is needed); two arms."""

    name = "needle_handover"
    description = ("Pick up the needle with the first arm, hand it over to the second arm, grasping it near "
                   "the tip end of the arc, then release it with the first arm.")
    n_active_arms = 2

    def build(self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left) -> TaskScene:
        """The pickup scene with the target marker reused as the presentation point."""
        scene = super().build(world, rng, center_world_m=center_world_m, render_seg_left=render_seg_left)
        _tail_toward_first_arm(world, scene.object, np.asarray(center_world_m, float))
        c = np.asarray(center_world_m, float)
        scene.extra["present_world_m"] = c + np.array([rng.uniform(-0.006, 0.006), rng.uniform(-0.006, 0.006), 0.028])
        return scene

    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Arm 1 grasps near the tail, presents; arm 2 grasps in RECEIVE_REGION; arm 1 opens and retracts."""
        giver, taker = ctx.active_arms[0], ctx.active_arms[1]
        rng = ctx.rng
        yield from pickup_segments(ctx, giver, rng.uniform(0.15, 0.3), close=True,
                                   carry_to_world_m=ctx.scene.extra["present_world_m"])
        needle = ctx.scene.object
        delta = ctx.scene.extra["present_world_m"] - needle_centroid(ctx.world, needle)
        yield Segment(duration_s=1.0 * rng.uniform(0.85, 1.2),
                      targets={giver: translated(ctx.arms[giver].tip_pose(), delta)}, label="present")
        yield Segment(duration_s=0.3, label="settle")
        if ctx.mode == "wrong_region":
            s2 = rng.uniform(0.38, 0.48)
        else:
            lo, hi = RECEIVE_REGION
            s2 = rng.uniform(lo + 0.08, hi - 0.08)
        pt, tangent = needle_frame_at(ctx.world, needle, s2)
        arm2 = ctx.arms[taker]
        hinge = reachable_hinge(arm2, tangent, lambda h: [translated(grasp_pose(arm2, pt, h), (0, 0, 0.015)),
                                                          grasp_pose(arm2, pt, h)])
        T2 = grasp_pose(arm2, pt, hinge)
        yield Segment(duration_s=1.2 * rng.uniform(0.85, 1.2), targets={taker: translated(T2, (0, 0, 0.015))},
                      jaw={taker: "open"}, label="receive_approach")
        yield Segment(duration_s=0.6, targets={taker: T2}, label="receive_descend")
        yield Segment(duration_s=0.4, jaw={} if ctx.mode == "no_close" else {taker: "close"}, label="receive_grasp")
        yield Segment(duration_s=0.4, jaw={giver: "open"}, label="release")
        T1 = ctx.arms[giver].tip_pose()
        yield Segment(duration_s=0.8, targets={giver: translated(T1, (0, 0, 0.02))}, label="giver_retract")
        yield Segment(duration_s=0.6, label="hold")

    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Arm 2 alone holds the needle, in RECEIVE_REGION, stably, taken from arm 1: its grasp began while arm 1
        held the needle (a needle picked up from the tissue by arm 2 is a pickup, not a handover)."""
        giver, taker = ctx.active_arms[0], ctx.active_arms[1]
        if ctx.graspers[giver].holding is not None:
            return Outcome(success=False, reason=f"{giver} still holds the needle")
        ok, why = held_stably(ctx, taker, ctx.fps)
        if not ok:
            return Outcome(success=False, reason=why)
        if giver not in ctx.graspers[taker].grasp.co_holders:
            return Outcome(success=False, reason=f"{taker} took the needle without a handover ({giver} did not hold "
                                                 f"it when {taker} grasped)")
        s = ctx.graspers[taker].grasp.arc_param
        lo, hi = RECEIVE_REGION
        if not lo <= s <= hi:
            return Outcome(success=False, reason=f"{taker} holds the needle at s = {s:.2f}, outside [{lo}, {hi}]")
        return Outcome(success=True, reason=f"{taker} holds the needle at s = {s:.2f}")


#: How far right of the scene centre (world +x) arm 1's whole grasp region (s up to 0.3) must lie, metres.
GIVER_MIN_X_M = 0.010
#: Arc parameters sampled over arm 1's grasp region (the expert picks up at s in [0.15, 0.3]).
GIVER_REGION_S = tuple(np.linspace(0.1, 0.35, 6))


def _tail_toward_first_arm(world: SimWorld, needle, center_world_m: np.ndarray) -> None:
    """Turn the needle 180 degrees about the vertical through its centroid when its tail end (where arm 1 grasps)
    lies on the second arm's side (world -x; both robots put their first arm's port at +x), then slide it along x
    until the tail's whole grasp region is at least GIVER_MIN_X_M on the first arm's side of the scene centre.

    The roles are fixed by arm order in the success rule, while a policy assigns grasps to arms by proximity
    (paper Sec. III-D); with the tail toward the first arm, who gives and who receives is observable from the
    object, as in the paper's setup. Nothing random is drawn, so the rest of each seed is unchanged.
    """
    import pybullet as p

    from flowkit.sim.grasp import _quat_xyzw

    cid = world.client_id
    giver = np.stack([needle_frame_at(world, needle, float(a))[0] for a in GIVER_REGION_S])
    receiver = np.stack([needle_frame_at(world, needle, float(a))[0] for a in np.linspace(*RECEIVE_REGION, 4)])
    pos, orn = p.getBasePositionAndOrientation(needle.body_id, physicsClientId=cid)  # pybullet's own base frame
    R = np.asarray(p.getMatrixFromQuaternion(orn), dtype=np.float64).reshape(3, 3)
    pos = np.asarray(pos, dtype=np.float64)
    if giver[:, 0].mean() < receiver[:, 0].mean():
        c = needle_centroid(world, needle)
        Rz = np.diag([-1.0, -1.0, 1.0])
        R, pos = Rz @ R, Rz @ (pos - c) + c
        giver = (giver - c) @ Rz.T + c
    shift = max(0.0, float(center_world_m[0]) + GIVER_MIN_X_M - float(giver[:, 0].min()))
    pos = pos + np.array([shift, 0.0, 0.0])
    p.resetBasePositionAndOrientation(needle.body_id, pos.tolist(), _quat_xyzw(R), physicsClientId=cid)
