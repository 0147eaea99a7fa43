"""Grasp and release of a rigid and of a soft object through the constraint logic."""

from __future__ import annotations

import numpy as np
from sim_helpers import down_pose

from flowkit.sim import assets
from flowkit.sim.grasp import GraspConfig, Grasper
from flowkit.sim.tasks._scene import add_needle, needle_frame_at
from flowkit.sim.world import SimWorld


def _settle(world, graspers, n):
    for _ in range(n):
        for g in graspers:
            g.sync()
        world.step()


def test_rigid_needle_grasp_lift_release(stand_in_arm):
    with SimWorld(deformable=False) as world:
        world.add_box((0.05, 0.05, 0.005), (0, 0, -0.005))
        needle = add_needle(world, np.random.default_rng(0), (0.0, 0.0, 0.0008), 0.3)
        _settle(world, [], 60)
        pt, _ = needle_frame_at(world, needle, 0.5)
        arm = stand_in_arm(down_pose(pt))
        arm.place_midpoint(pt)
        g = Grasper(world, arm, GraspConfig())
        arm.jaw_closed = True
        g.sync()
        assert g.holding == "needle" and abs(g.grasp.arc_param - 0.5) < 0.03
        z0 = world.body_pose(needle.body_id)[2, 3]
        for i in range(120):  # lift 2 cm
            arm.place_midpoint(pt + np.array([0, 0, 0.02 * (i + 1) / 120]))
            _settle(world, [g], 1)
        assert world.body_pose(needle.body_id)[2, 3] - z0 > 0.018
        arm.jaw_closed = False
        _settle(world, [g], 120)
        assert g.holding is None
        assert world.body_pose(needle.body_id)[2, 3] - z0 < 0.003  # fell back onto the bed


def test_closing_away_from_the_needle_grasps_nothing(stand_in_arm):
    with SimWorld(deformable=False) as world:
        world.add_box((0.05, 0.05, 0.005), (0, 0, -0.005))
        add_needle(world, np.random.default_rng(0), (0.0, 0.0, 0.0008), 0.3)
        arm = stand_in_arm(down_pose((0.03, 0.03, 0.002)))
        arm.place_midpoint((0.03, 0.03, 0.002))
        g = Grasper(world, arm, GraspConfig())
        arm.jaw_closed = True
        g.sync()
        assert g.holding is None


def test_soft_sheet_grasp_lift_release(stand_in_arm):
    with SimWorld(deformable=True) as world:
        bed = world.add_box((0.05, 0.05, 0.005), (0, 0, -0.005))
        sheet = world.add_soft_sheet("sheet", assets.sheet_obj(7, 7, 0.04, 0.04), (0, 0, 0.003), texture=("shell", 0))
        world.anchor_nodes_to_body(sheet.body_id, [42, 43, 44, 45, 46, 47, 48], bed)  # +y edge
        _settle(world, [], 120)
        nodes0 = world.soft_nodes(sheet.body_id)
        corner = nodes0[3]  # middle of the -y edge
        arm = stand_in_arm(down_pose(corner))
        arm.place_midpoint(corner)
        g = Grasper(world, arm, GraspConfig())
        arm.jaw_closed = True
        g.sync()
        assert g.holding == "sheet" and 3 in g.grasp.anchored_nodes
        for i in range(240):
            arm.place_midpoint(corner + np.array([0, 0.0, 0.02 * (i + 1) / 240]))
            _settle(world, [g], 1)
            world.check_stability(world.physics.dt_s)
        lifted = world.soft_nodes(sheet.body_id)
        assert lifted[3, 2] - nodes0[3, 2] > 0.015
        assert lifted[10, 2] - nodes0[10, 2] > 0.004  # the neighbour row follows through the springs
        arm.jaw_closed = False
        _settle(world, [g], 360)
        assert g.holding is None
        dropped = world.soft_nodes(sheet.body_id)
        assert dropped[3, 2] < lifted[3, 2] - 0.01
        assert np.all(np.isfinite(dropped))


def test_grasp_anchors_the_nodes_of_the_right_part_of_a_two_part_soft_object(stand_in_arm):
    """A soft object of two sheets: node indices are concatenated, the anchor goes to the part that owns it."""
    with SimWorld(deformable=True) as world:
        bed = world.add_box((0.05, 0.05, 0.005), (0, 0, -0.005))
        mesh = assets.sheet_obj(5, 5, 0.02, 0.02)
        parts = [world.add_soft_sheet("halves", mesh, (x, 0, 0.003), texture=("shell", 0), mass_kg=0.01,
                                      register=False) for x in (-0.011, 0.011)]
        for q in parts:
            world.anchor_nodes_to_body(q.body_id, [20, 21, 22, 23, 24], bed)  # +y edges
        obj = world.add_soft_object("halves", parts)
        assert obj.body_ids == (parts[0].body_id, parts[1].body_id) and obj.num_nodes == 50
        assert obj.locate_node(27) == (parts[1].body_id, 2)
        _settle(world, [], 60)
        target = world.soft_nodes(parts[1].body_id)[2]  # middle of the second sheet's -y edge
        assert np.allclose(world.object_points_world(obj)[27], target)
        arm = stand_in_arm(down_pose(target))
        arm.place_midpoint(target)
        g = Grasper(world, arm, GraspConfig(soft_radius_m=0.004))
        arm.jaw_closed = True
        g.sync()
        assert g.holding == "halves" and 27 in g.grasp.anchored_nodes
        assert all(i >= 25 for i in g.grasp.anchored_nodes)
        first0 = world.soft_nodes(parts[0].body_id)[2].copy()
        for i in range(120):
            arm.place_midpoint(target + np.array([0, 0, 0.015 * (i + 1) / 120]))
            _settle(world, [g], 1)
            world.check_stability(world.physics.dt_s)
        assert world.soft_nodes(parts[1].body_id)[2, 2] - target[2] > 0.012
        assert abs(world.soft_nodes(parts[0].body_id)[2, 2] - first0[2]) < 0.002  # the other sheet stays
