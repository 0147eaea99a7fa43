"""``bimanual_reveal``: two arms grasp the lips of the opening in a phantom shell and retract them apart until
the tumour underneath is fully visible.

The shell is two soft half-sheets (two pybullet soft bodies) that meet along the opening: their outer
boundaries and the two ends of the opening are anchored to the bed, the lips in between are free. One
slit mesh would open physically too, but TinyRenderer draws a soft body's surface across its slit, so
the tumour never shows in the segmentation buffer; two bodies have no surface between them.
"""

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
    grasp_pose,
    reachable_hinge,
    register_task,
    translated,
    visible_fraction,
)
from flowkit.sim.world import SimWorld

#: "Fully visible": at most this fraction of the tumour's unoccluded pixels covered by the shell.
MAX_COVERED_FRACTION = 0.05
#: Nodes of one half-sheet (along x, along y); the whole shell is 2 * nx - 1 columns wide, as a 13 x 11 sheet.
HALF_NODES = (7, 11)
SHELL_SIZE_M = (0.07, 0.06)
#: Rows (along y) where the lips of the two halves are joined (anchored): the opening runs between them.
OPENING_ROWS = (1, 9)
#: Gap between the two halves' lips at rest, metres (soft bodies must not start in contact).
LIP_GAP_M = 0.001
#: Closed-loop retraction: up to this many extra pulls of EXTRA_PULL_M per lip while the tumour is covered.
EXTRA_PULLS = 2
EXTRA_PULL_M = 0.006


@register_task
class BimanualReveal(Task):
    """A soft shell (two half-sheets meeting at an opening along y) spans a frame over a tumour."""

    name = "bimanual_reveal"
    description = "Grasp both sides of the opening in the phantom shell and retract them apart until the tumour is fully visible."
    deformable = True
    n_active_arms = 2

    def build(self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left) -> TaskScene:
        """Bed, frame, tumour (static sphere) and the two shell halves, boundaries anchored to the bed."""
        c = np.asarray(center_world_m, float)
        bed = add_tissue_bed(world, rng, c)
        r = 0.0065 + rng.uniform(-0.0008, 0.0008)
        tumour_pos = c + np.array([rng.uniform(-0.003, 0.003), rng.uniform(-0.004, 0.004), r - 0.003])
        tumour = world.add_mesh(assets.ellipsoid_obj((r, r, r)), tumour_pos, texture=("tumour", int(rng.integers(1 << 30))))
        tumour_ref = render_seg_left() == tumour
        z_shell = tumour_pos[2] + r + 0.018  # deep pit: the sagging shell and its closed opening hang clear of the tumour
        sx, sy = SHELL_SIZE_M
        # A rigid frame under the shell boundary (visual only) so the shell looks mounted.
        tex = ("shell", int(rng.integers(1 << 30)))
        for dx, dy, hx, hy in ((0, sy / 2, sx / 2, 0.003), (0, -sy / 2, sx / 2, 0.003),
                               (sx / 2, 0, 0.003, sy / 2), (-sx / 2, 0, 0.003, sy / 2)):
            world.add_box((hx, hy, z_shell / 2 - c[2] / 2 if z_shell > c[2] else 0.001),
                          (c[0] + dx, c[1] + dy, (c[2] + z_shell) / 2 - 0.001), texture=tex, collide=False)
        nx, ny = HALF_NODES
        half_w = sx / 2 - LIP_GAP_M / 2
        mesh = assets.sheet_obj(nx, ny, half_w, sy)
        mass = world.physics.sheet_mass_kg / 2  # the same mass per node as one whole sheet
        parts, lips = [], []
        for sign in (-1.0, 1.0):  # -x half, then +x half
            pos = (c[0] + sign * (LIP_GAP_M / 2 + half_w / 2), c[1], z_shell)
            part = world.add_soft_sheet("shell", mesh, pos, texture=tex, mass_kg=mass, register=False)
            lip = 0 if sign > 0 else nx - 1  # the column at the opening
            j0, j1 = OPENING_ROWS
            anchored = [j * nx + i for j in range(ny) for i in range(nx)
                        if (i in (0, nx - 1) and (i != lip or j <= j0 or j >= j1)) or j in (0, ny - 1)]
            world.anchor_nodes_to_body(part.body_id, anchored, bed)
            parts.append(part)
            lips.append(lip)
        shell = world.add_soft_object("shell", parts)
        return TaskScene(
            object=shell, center_world_m=c.copy(),
            extra={"bed": bed, "tumour": tumour, "tumour_ref": tumour_ref, "lip_cols": tuple(lips),
                   "opening_rows": list(range(OPENING_ROWS[0] + 1, OPENING_ROWS[1])), "nx": nx},
        )

    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Both arms pinch the lips next to the opening, then pull them apart (-x / +x) and up."""
        rng = ctx.rng
        speed = rng.uniform(0.85, 1.2)
        shell = ctx.scene.object
        nx = ctx.scene.extra["nx"]
        rows = ctx.scene.extra["opening_rows"]
        row = rows[len(rows) // 2 + int(rng.integers(-1, 2))]
        # The arm on the +x side (larger remote-centre x) takes the +x half.
        arms = sorted(ctx.active_arms, key=lambda n: ctx.arms[n].remote_center_world()[0])
        plans = {}
        for name, body, lip, sign in zip(arms, shell.body_ids, ctx.scene.extra["lip_cols"], (-1.0, 1.0)):
            nodes = ctx.world.soft_nodes(body)
            a, b = nodes[row * nx + lip], nodes[row * nx + lip - int(sign)]
            target = a + 0.5 * (b - a)  # between the lip column and the next one outward
            hinge = nodes[(row + 1) * nx + lip] - nodes[(row - 1) * nx + lip]
            pull = np.array([sign * rng.uniform(0.022, 0.03), rng.uniform(-0.003, 0.003), rng.uniform(0.012, 0.018)])
            arm = ctx.arms[name]

            def plan(h, arm=arm, target=target, pull=pull):
                T = grasp_pose(arm, target, h)
                return [translated(T, (0, 0, 0.02)), T, translated(T, pull)]

            T_grasp = grasp_pose(arm, target, reachable_hinge(arm, hinge, plan))
            plans[name] = (T_grasp, pull)
        yield Segment(duration_s=1.0 * speed, targets={n: translated(T, (0, 0, 0.02)) for n, (T, _) in plans.items()},
                      jaw={n: "open" for n in plans}, label="approach")
        yield Segment(duration_s=0.6 * speed, targets={n: T for n, (T, _) in plans.items()}, label="descend")
        if ctx.mode == "no_close":
            yield Segment(duration_s=0.3, label="grasp")
        else:
            yield Segment(duration_s=0.3, jaw={n: "close" for n in plans}, label="grasp")
        yield Segment(duration_s=1.6 * speed, targets={n: translated(T, pull) for n, (T, pull) in plans.items()},
                      label="retract")
        yield Segment(duration_s=0.6, label="hold")
        # Visual feedback, as a surgeon would: while the tumour is not fully visible (the same test as the
        # success check, on the same state), pull both lips further apart and hold again.
        for _ in range(EXTRA_PULLS):
            if self._tumour_visible(ctx) >= 1.0 - MAX_COVERED_FRACTION:
                break
            extra = {}
            for name, sign in zip(arms, (-1.0, 1.0)):
                T = ctx.arms[name].tip_pose()
                extra[name] = translated(T, (sign * EXTRA_PULL_M, 0.0, 0.002))
            yield Segment(duration_s=0.6, targets=extra, label="retract")
            yield Segment(duration_s=0.6, label="hold")

    @staticmethod
    def _tumour_visible(ctx: EpisodeContext) -> float:
        """Fraction of the tumour's reference pixels not covered by the shell, in the left camera now."""
        ref = ctx.scene.extra["tumour_ref"]
        return visible_fraction(ctx.render_seg_left(), ref, list(ctx.scene.object.body_ids))

    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Tumour fully visible: at most MAX_COVERED_FRACTION of its reference pixels covered by the shell."""
        frac = self._tumour_visible(ctx)
        ok = (1.0 - frac) <= MAX_COVERED_FRACTION
        return Outcome(success=ok, reason=f"tumour {100 * frac:.0f}% visible (need {100 * (1 - MAX_COVERED_FRACTION):.0f}%)")
