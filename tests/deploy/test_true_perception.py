"""`--perception true` builds the observation by the true-label dataset's rules (flowkit.sim.truth_dataset)."""

from types import SimpleNamespace

import numpy as np

from flowkit.deploy.rollout import _TruePerception


def _ctx(frames, visible):
    return SimpleNamespace(object_history_world_m=frames, object_visible_history=visible)


def test_true_perception_uses_the_visible_points_and_the_true_visibility():
    rng = np.random.default_rng(0)
    pts0 = rng.uniform(-0.01, 0.01, (40, 3)) + np.array([0.1, 0.0, 0.05])
    vis0 = np.ones(40, bool)
    vis0[30:] = False  # ten points hidden at frame 0: no query among them, not in the origin
    perc = _TruePerception(num_queries=8, num_points=64, seed=0)
    o0 = perc.observe(_ctx([pts0], [vis0]))
    np.testing.assert_allclose(o0.origin_world_m, pts0[:30].mean(axis=0))
    assert set(perc.q_idx.tolist()) <= set(range(30)) and len(perc.q_idx) == 8
    assert o0.cloud_count == 30 and o0.query_visible.all()
    # Frame 1: everything moved 1 mm in x, a jaw hides points 0-9 (some queries among them).
    pts1 = pts0 + np.array([0.001, 0.0, 0.0])
    vis1 = np.ones(40, bool)
    vis1[:10] = False
    o1 = perc.observe(_ctx([pts0, pts1], [vis0, vis1]))
    np.testing.assert_allclose(o1.queries_obj_m, pts1[perc.q_idx] - o0.origin_world_m, atol=1e-6)  # always known
    np.testing.assert_array_equal(o1.query_visible, perc.q_idx >= 10)
    assert o1.cloud_count == 30 and o1.cloud_prev_count == 30
    real_now = o1.cloud_obj_m[: o1.cloud_count] + o0.origin_world_m
    d = np.linalg.norm(real_now[:, None] - pts1[None], axis=-1).min(axis=1)
    assert d.max() < 1e-6  # every real row is a true point ...
    nearest = np.linalg.norm(real_now[:, None] - pts1[None], axis=-1).argmin(axis=1)
    assert vis1[nearest].all()  # ... and a visible one


def test_without_rendered_frames_every_simulator_point_is_used():
    pts = np.random.default_rng(1).uniform(-0.01, 0.01, (20, 3))
    perc = _TruePerception(num_queries=4, num_points=32, seed=0)
    o = perc.observe(_ctx([pts], []))
    assert perc.q_idx[0] == 0 and len(set(perc.q_idx.tolist())) == 4  # FPS from point 0
    np.testing.assert_allclose(o.origin_world_m, pts.mean(axis=0))
    assert o.cloud_obj_m.shape == (32, 3) and o.query_visible is None
