"""``bimanual_reveal``: two arms grasp the lips of a slit in a phantom shell and retract them apart until the
tumour underneath is fully visible."""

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
    register_task,
    translated,
    visible_fraction,
)
from flowkit.sim.world import SimWorld

#: "Fully visible": at most this fraction of the tumour's unoccluded pixels covered by the shell.
MAX_COVERED_FRACTION = 0.05
SHELL_NODES = (13, 11)
SHELL_SIZE_M = (0.07, 0.06)
SLIT_ROWS = (1, 9)


@register_task
class BimanualReveal(Task):
    """A soft shell spans a frame over a tumour; a slit along y in its middle is the opening."""

    name = "bimanual_reveal"
    description = "Grasp both sides of the opening in the phantom shell and retract them apart until the tumour is fully visible."
    deformable = True
    n_active_arms = 2

    def build(self, world: SimWorld, rng: np.random.Generator, *, center_world_m: np.ndarray, render_seg_left) -> TaskScene:
        """Bed, frame, tumour (static sphere) and slit shell whose boundary is anchored to the frame."""
        c = np.asarray(center_world_m, float)
        bed = add_tissue_bed(world, rng, c)
        r = 0.0065 + rng.uniform(-0.0008, 0.0008)
        tumour_pos = c + np.array([rng.uniform(-0.003, 0.003), rng.uniform(-0.004, 0.004), r - 0.003])
        tumour = world.add_mesh(assets.ellipsoid_obj((r, r, r)), tumour_pos, texture=("tumour", int(rng.integers(1 << 30))))
        tumour_ref = render_seg_left() == tumour
        z_shell = tumour_pos[2] + r + 0.018  # deep pit: the sagging shell and its closed slit hang clear of the tumour
        sx, sy = SHELL_SIZE_M
        # A rigid frame under the shell boundary (visual only) so the shell looks mounted.
        tex = ("shell", int(rng.integers(1 << 30)))
        for dx, dy, hx, hy in ((0, sy / 2, sx / 2, 0.003), (0, -sy / 2, sx / 2, 0.003),
                               (sx / 2, 0, 0.003, sy / 2), (-sx / 2, 0, 0.003, sy / 2)):
            world.add_box((hx, hy, z_shell / 2 - c[2] / 2 if z_shell > c[2] else 0.001),
                          (c[0] + dx, c[1] + dy, (c[2] + z_shell) / 2 - 0.001), texture=tex, collide=False)
        nx, ny = SHELL_NODES
        shell = world.add_soft_sheet(
            "shell", assets.sheet_obj(nx, ny, sx, sy, slit_rows=SLIT_ROWS), (c[0], c[1], z_shell), texture=tex
        )
        boundary = [j * nx + i for j in range(ny) for i in range(nx) if i in (0, nx - 1) or j in (0, ny - 1)]
        world.anchor_nodes_to_body(shell.body_id, boundary, bed)
        mid = nx // 2
        rows = list(range(SLIT_ROWS[0] + 1, SLIT_ROWS[1]))
        return TaskScene(
            object=shell, center_world_m=c.copy(),
            extra={"bed": bed, "tumour": tumour, "tumour_ref": tumour_ref, "lip_cols": (mid - 1, mid + 1),
                   "slit_rows": rows, "nx": nx},
        )

    def expert(self, ctx: EpisodeContext) -> Iterator[Segment]:
        """Both arms pinch the lips next to the slit, then pull them apart (-x / +x) and up."""
        rng = ctx.rng
        speed = rng.uniform(0.85, 1.2)
        nodes = ctx.world.soft_nodes(ctx.scene.object.body_id)
        nx = ctx.scene.extra["nx"]
        rows = ctx.scene.extra["slit_rows"]
        row = rows[len(rows) // 2 + int(rng.integers(-1, 2))]
        # The arm on the +x side (larger remote-centre x) takes the +x lip.
        arms = sorted(ctx.active_arms, key=lambda n: ctx.arms[n].remote_center_world()[0])
        col_minus, col_plus = ctx.scene.extra["lip_cols"]
        plans = {}
        for name, col, sign in ((arms[0], col_minus, -1.0), (arms[1], col_plus, 1.0)):
            a, b = nodes[row * nx + col], nodes[row * nx + col + int(sign)]
            target = a + 0.5 * (b - a)  # between the lip column and the next one outward
            hinge = nodes[(row + 1) * nx + col] - nodes[(row - 1) * nx + col]
            T_grasp = grasp_pose(ctx.arms[name], target, hinge)
            pull = np.array([sign * rng.uniform(0.022, 0.03), rng.uniform(-0.003, 0.003), rng.uniform(0.012, 0.018)])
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

    def check_success(self, ctx: EpisodeContext) -> Outcome:
        """Tumour fully visible: at most MAX_COVERED_FRACTION of its reference pixels covered by the shell."""
        ref = ctx.scene.extra["tumour_ref"]
        frac = visible_fraction(ctx.render_seg_left(), ref, [ctx.scene.object.body_id])
        ok = (1.0 - frac) <= MAX_COVERED_FRACTION
        return Outcome(success=ok, reason=f"tumour {100 * frac:.0f}% visible (need {100 * (1 - MAX_COVERED_FRACTION):.0f}%)")
