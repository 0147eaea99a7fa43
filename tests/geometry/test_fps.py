"""One farthest-point sampling: the open3d path, the numpy definition, the old per-module loops it replaced and
the batched torch one inside the encoder all pick the same points."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.etl.stages.pointclouds import resample_exact
from flowkit.geometry.fps import farthest_point_rows, farthest_point_sampling


def _clouds():
    rng = np.random.default_rng(0)
    yield "gaussian", rng.normal(size=(3000, 3)) * 0.01
    yield "rounded (many ties)", np.round(rng.normal(size=(2500, 3)) * 0.01, 3)
    g = np.arange(14, dtype=np.float64) * 1e-3
    yield "grid (all ties)", np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    yield "5 distinct points repeated", np.repeat(rng.normal(size=(5, 3)), 300, axis=0)


@pytest.mark.parametrize(("name", "points"), list(_clouds()), ids=[n for n, _ in _clouds()])
def test_open3d_and_numpy_pick_the_same_rows(name, points):
    pytest.importorskip("open3d")
    k = 512
    want = points[np.sort(farthest_point_sampling(points, k))]
    np.testing.assert_array_equal(farthest_point_rows(points, k, use_open3d=True), want)
    np.testing.assert_array_equal(farthest_point_rows(points, k, use_open3d=False), want)
    fast, n_fast = resample_exact(points, k, fast=True)
    slow, n_slow = resample_exact(points, k, fast=False)
    np.testing.assert_array_equal(fast, slow)
    assert n_fast == n_slow == k


def test_rows_keep_input_order_and_start_index_is_honoured():
    pts = np.array([[0.0, 0, 0], [10, 0, 0], [1, 0, 0], [5, 0, 0]])
    np.testing.assert_array_equal(farthest_point_rows(pts, 2, start_index=3), pts[[0, 3]])  # 3, then 0 (5 m away)
    np.testing.assert_array_equal(farthest_point_rows(pts, 9), pts)  # k >= N keeps everything


def _old_annotator_loop(cand: np.ndarray, num: int, start: int) -> list[int]:
    """flowkit.sim.record.annotate_prompts before it called farthest_point_sampling (Euclidean distances)."""
    chosen = [start]
    d = np.linalg.norm(cand - cand[start], axis=1)
    while len(chosen) < min(num, len(cand)):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(cand - cand[k], axis=1))
    return chosen


def test_the_replaced_loops_agree_with_the_shared_fps():
    rng = np.random.default_rng(3)
    ys, xs = np.nonzero(np.ones((30, 40), bool))  # integer pixels: ties everywhere
    cand = np.stack([xs, ys], axis=1).astype(np.float64)
    for seed in range(5):
        start = int(np.random.default_rng(seed).integers(len(cand)))
        assert farthest_point_sampling(cand, 5, start_index=start).tolist() == _old_annotator_loop(cand, 5, start)
    surface = rng.normal(size=(400, 3))  # flowkit.train.synthetic's old _fps: the same loop from index 0
    assert farthest_point_sampling(surface, 32, start_index=0).tolist() == _old_annotator_loop(surface, 32, 0)


def test_the_encoders_batched_torch_fps_agrees():
    torch = pytest.importorskip("torch")
    from flowkit.model.pointnet2 import farthest_point_sample

    clouds = np.random.default_rng(1).normal(size=(3, 200, 3))
    got = farthest_point_sample(torch.from_numpy(clouds), 24).numpy()
    for b in range(3):
        assert got[b].tolist() == farthest_point_sampling(clouds[b], 24, start_index=0).tolist()
