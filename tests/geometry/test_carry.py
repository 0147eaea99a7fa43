"""Lost queries carried by the closed jaw that holds them (flowkit.geometry.carry), on hand-made sequences."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError, InputError
from flowkit.geometry.carry import JawCarry, carry_with_jaws

MM = 1e-3


def _needle(T):
    """4 queries on a line at x = 0, 2, 4, 20 mm, static, visible until frame 5."""
    q = np.tile(np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 0, 0], [20.0, 0, 0]]) * MM, (T, 1, 1))
    vis = np.ones((T, 4), bool)
    vis[5:] = False
    return q, vis


def test_a_lifted_query_follows_the_closed_jaw_and_a_far_one_is_not_carried():
    T = 10
    q, vis = _needle(T)
    jaw = np.tile(np.array([[[1.0, 0, 0]]]) * MM, (T, 1, 1))
    for t in range(5, T):  # lifted 1 mm a frame from frame 5 on
        jaw[t, 0, 2] = (t - 4) * MM
    closed = np.zeros((T, 1), bool)
    closed[3:] = True
    out, carried = carry_with_jaws(q, vis, jaw, closed, radius_m=6 * MM)
    assert not carried[:5].any() and np.allclose(out[:5], q[:5])
    # Queries 0-2 (within 6 mm of the jaw, x = 1 mm) rise with it; query 3 (19 mm away) is lost, not carried.
    assert carried[5:, :3].all() and not carried[:, 3].any()
    for t in range(5, T):
        np.testing.assert_allclose(out[t, :3], q[4, :3] + np.array([0.0, 0.0, (t - 4) * MM]), atol=1e-12)
    assert np.isnan(out[5:, 3]).all()


def test_a_query_hidden_by_the_approaching_jaw_is_carried_from_where_the_jaw_closes():
    T = 10
    q, vis = _needle(T)
    vis[:, :] = True
    vis[2:, 0] = False  # query 0 hidden from frame 2, before the jaw closes at frame 4
    vis[6:] = False
    jaw = np.tile(np.array([[[0.0, 0, 3.0]]]) * MM, (T, 1, 1))
    jaw[3:6, 0, 2] = 1 * MM  # arrives 1 mm above query 0 at frame 3, closes at frame 4; lifted from frame 6
    for t in range(6, T):
        jaw[t, 0, 2] = (1 + 2 * (t - 5)) * MM
    closed = np.zeros((T, 1), bool)
    closed[4:] = True
    out, carried = carry_with_jaws(q, vis, jaw, closed, radius_m=6 * MM)
    # Frames 4-5: attached, the jaw does not move: carried where it was. Then up with the jaw, offset from the closure.
    np.testing.assert_allclose(out[5, 0], q[0, 0], atol=1e-12)
    np.testing.assert_allclose(out[9, 0], q[0, 0] + np.array([0.0, 0.0, 8 * MM]), atol=1e-12)
    assert not carried[:4, 0].any() and carried[4:, 0].all()


def test_a_jaw_misread_closed_beside_a_static_visible_object_does_not_drag_it():
    T = 10
    q, vis = _needle(T)
    vis[:, :] = True
    vis[1:, 0] = False  # hidden under the descending jaw, which reads closed all along
    jaw = np.zeros((T, 1, 3))
    for t in range(T):
        jaw[t, 0] = [0.0, 0.0, max(6 - t, 1) * MM]  # descends 1 mm a frame to 1 mm above, then rests
    closed = np.ones((T, 1), bool)
    out, carried = carry_with_jaws(q, vis, jaw, closed, radius_m=8 * MM)
    # While the jaw descends and queries 1-3 stay put, query 0 is not moved (vetoed); once the jaw rests it is
    # carried, still where it was.
    assert not carried[1:6, 0].any()
    assert carried[6:, 0].all()
    np.testing.assert_allclose(out[6:, 0], np.tile(q[0, 0], (T - 6, 1)), atol=1e-12)
    # Without the veto's support (too few visible queries), the same jaw would have dragged it down.
    out2, carried2 = carry_with_jaws(q, vis, jaw, closed, radius_m=8 * MM, min_visible_veto=4)
    assert carried2[1:, 0].all() and out2[5, 0, 2] < q[0, 0, 2] - 3 * MM


def test_an_opened_jaw_releases_and_a_seen_query_is_its_own():
    carry = JawCarry(1, 1, radius_m=5 * MM)
    p0 = np.zeros((1, 3))
    up = np.array([[0.0, 0.0, 2 * MM]])
    out, c = carry.step(p0, np.array([True]), np.array([[0.0, 0.0, 1 * MM]]), np.array([True]))
    assert not c[0] and np.allclose(out, p0)
    out, c = carry.step(p0, np.array([False]), up + [[0.0, 0.0, 1 * MM]], np.array([True]))
    assert c[0] and np.allclose(out, up)
    out, c = carry.step(p0, np.array([False]), up + [[0.0, 0.0, 3 * MM]], np.array([False]))  # opened
    assert not c[0] and np.isnan(out).all()
    out, c = carry.step(p0, np.array([False]), up + [[0.0, 0.0, 5 * MM]], np.array([True]))
    assert c[0] and np.allclose(out, up)  # re-grasped where it was left: the new closure is its reference
    with pytest.raises(InputError, match="JawCarry.step"):
        carry.step(np.zeros((2, 3)), np.ones(2, bool), np.zeros((1, 3)), np.ones(1, bool))
    with pytest.raises(ConfigError, match="radius_m"):
        JawCarry(1, 1, radius_m=0.0)


def test_with_the_robots_own_jaw_state_a_track_left_behind_is_carried():
    # trust_jaw: query 0 stays "visible" where the needle was (a track on the tissue) while the closed jaw lifts
    # 1 mm a frame; once the jaw has moved 3 mm it is carried from where it entered the jaw, and reported carried.
    # Query 1 really follows the jaw and stays the tracker's. Without trust_jaw the stuck track is believed.
    T = 8
    jaw = np.zeros((T, 1, 3))
    jaw[:, 0, 0] = 1 * MM
    jaw[2:, 0, 2] = (np.arange(2, T) - 1) * MM
    closed = np.ones((T, 1), bool)
    q = np.zeros((T, 2, 3))
    q[:, 1] = jaw[:, 0] + np.array([1 * MM, 0, 0])
    vis = np.ones((T, 2), bool)
    out, carried = carry_with_jaws(q, vis, jaw, closed, radius_m=6 * MM)
    assert not carried.any() and np.allclose(out, q)
    carry = JawCarry(2, 1, radius_m=6 * MM, trust_jaw=True)
    res = [carry.step(q[t], vis[t], jaw[t], closed[t]) for t in range(T)]
    c0 = np.array([c[0] for _, c in res])
    assert not c0[:4].any() and c0[4:].all()  # the jaw is 3 mm up at frame 4
    np.testing.assert_allclose(res[-1][0][0], jaw[-1, 0] - jaw[0, 0], atol=1e-12)
    assert not any(c[1] for _, c in res)
    np.testing.assert_allclose(res[-1][0][1], q[-1, 1], atol=1e-12)
