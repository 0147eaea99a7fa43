"""Known-answer tests of flowkit.geometry: FPS, bilinear sampling with holes, window medians, frames."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.geometry import (
    backproject,
    bilinear_sample,
    farthest_point_sampling,
    object_origin_world,
    transform_points,
    window_median,
    world_to_object,
)
from flowkit.geometry.frames import T_world_object


def test_fps_square_corners_and_centre():
    corners = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    # from corner 0 the opposite corner is farthest (d^2 = 8); corners 1 and 3 then tie at d^2 = 4
    assert farthest_point_sampling(corners, 4, start_index=0).tolist() == [0, 2, 1, 3]
    # with the centre: it is nearest the centroid so it starts; every corner is then sqrt(2) from the
    # nearest chosen point, so ties go by index
    pts = np.vstack([corners, [[1, 1]]])
    assert farthest_point_sampling(pts, 5).tolist() == [4, 0, 1, 2, 3]
    assert farthest_point_sampling(pts, 2).tolist() == [4, 0]


def test_fps_line_known_order_and_start_index():
    pts = np.arange(11, dtype=float)[:, None]  # 0..10 on a line
    assert farthest_point_sampling(pts, 3).tolist() == [5, 0, 10]
    assert farthest_point_sampling(pts, 3, start_index=0).tolist() == [0, 10, 5]
    assert farthest_point_sampling(pts, 20).shape == (11,)  # k > N: all points
    with pytest.raises(ValueError, match="finite"):
        farthest_point_sampling(np.array([[0.0], [np.nan]]), 1)


def test_bilinear_sample_exact_and_with_invalid_neighbour():
    img = np.array([[0.0, 1.0], [2.0, 3.0]])  # f(u, v) = u + 2 v
    assert bilinear_sample(img, np.array([0.25, 0.5])) == pytest.approx(1.25)
    assert np.isnan(bilinear_sample(img, np.array([1.5, 0.0])))  # beyond the last pixel centre
    holes = img.copy()
    holes[1, 1] = np.nan
    # valid weights at (0.5, 0.5): 0.25 each on 0, 1, 2 -> renormalised mean = 1.0
    assert bilinear_sample(holes, np.array([0.5, 0.5])) == pytest.approx(1.0)
    # exactly on the NaN pixel: its weight is 1, the others 0 -> NaN
    assert np.isnan(bilinear_sample(holes, np.array([1.0, 1.0])))


def test_window_median_counts_valid_fraction():
    img = np.full((5, 5), 2.0)
    img[2, 2] = 100.0
    img[0, 0] = np.nan
    med, frac = window_median(img, np.array([[2.2, 1.8], [0.0, 0.0]]), radius_px=1)
    assert med[0] == pytest.approx(2.0) and frac[0] == pytest.approx(1.0)
    # corner window: 4 in-image pixels, one of them NaN
    assert med[1] == pytest.approx(2.0) and frac[1] == pytest.approx(0.75)


def test_object_frame_is_a_translation_to_the_initial_centroid():
    # rectified camera 1 m above the world origin looking down (x_w = x_c, y_w = -y_c, z_w = 1 - z_c)
    T_world_rect = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]])
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    uv = np.array([[50.0, 40.0], [150.0, 40.0], [50.0, 140.0]])  # at z = 0.5: (0,0), (0.5,0), (0,0.5)
    p_rect = backproject(uv, np.full(3, 0.5), K)
    np.testing.assert_allclose(p_rect, [[0, 0, 0.5], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    p_world = transform_points(T_world_rect, p_rect)
    np.testing.assert_allclose(p_world, [[0, 0, 0.5], [0.5, 0, 0.5], [0, -0.5, 0.5]])
    origin = object_origin_world(np.vstack([p_world, [[np.nan] * 3]]))
    np.testing.assert_allclose(origin, [1 / 6, -1 / 6, 0.5])
    obj = world_to_object(p_world, origin)
    np.testing.assert_allclose(obj, [[-1 / 6, 1 / 6, 0], [1 / 3, 1 / 6, 0], [-1 / 6, -1 / 3, 0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(T_world_object(origin), obj), p_world, atol=1e-12)
    with pytest.raises(ValueError, match="empty"):
        object_origin_world(np.full((2, 3), np.nan))
