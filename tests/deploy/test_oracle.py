"""The oracle's demonstration clock and answers on a hand-made demonstration."""

import numpy as np

from flowkit.deploy.oracle import DemoTruth, OracleContactFlow, true_contact


def _demo(T=40, onset=20):
    """Two points static until ``onset``, then moving +1 mm/frame in x; held from ``onset`` on."""
    pts = np.zeros((T, 2, 3))
    pts[:, 1, 1] = 0.01
    for t in range(onset, T):
        pts[t, :, 0] = 0.001 * (t - onset)
    contact = np.zeros((T, 2))
    contact[onset + 1:, 0] = 0.9
    held = np.zeros(T, int)
    held[onset:] = 1
    return DemoTruth(points_world_m=pts, contact=contact, holding_count=held, success=True, reason="")


def test_clock_skips_idle_frames_then_waits_at_the_onset_until_the_grasp():
    demo = _demo()
    o = OracleContactFlow(demo, horizon=8)
    assert demo.onsets() == [20]
    o.advance(0, holding=0)
    assert o.tau == 20 - 4  # skipped the static stretch up to half a horizon before the onset
    o.advance(30, holding=0)
    assert o.tau == 20  # capped at the onset while nothing is held
    flow, contact = o.predict(demo.points_world_m[20], demo.points_world_m[20], holding=0)
    assert np.allclose(flow, 0.0)  # the object waits for the grasp...
    assert contact[0, 0] == 0.9 and contact[1, 0] == 0.0  # ...while the contact ahead stays visible
    o.advance(3, holding=1)  # the frames of the approach that ended in the grasp do not count
    assert o.tau == 20
    o.advance(3, holding=1)
    assert o.tau == 23
    now = demo.points_world_m[23]
    flow, contact = o.predict(now, now, holding=1)
    assert flow.shape == (2, 8, 3) and contact.shape == (2, 8)
    assert np.allclose(flow[:, :, 0], 0.001 * np.arange(1, 9)[None])  # X_demo[tau + h] - X_now


def test_flow_corrects_drift_and_clamps_at_the_end():
    demo = _demo()
    o = OracleContactFlow(demo, horizon=8)
    o.advance(0, 0)
    o.advance(100, 1)  # just grasped: resumes at the onset
    assert o.tau == 20
    o.advance(100, 1)
    assert o.tau == 39
    drifted = demo.points_world_m[39] + np.array([0.002, 0.0, 0.0])
    flow, _ = o.predict(drifted, drifted, holding=1)
    assert np.allclose(flow[:, :, 0], -0.002)  # back to where the demonstration ends, at every step


def test_queries_take_the_nearest_true_point():
    demo = _demo()
    o = OracleContactFlow(demo, horizon=4)
    o.advance(0, 0)
    q = np.array([[0.0, 0.0095, 0.0], [0.0, 0.0004, 0.0]])  # near point 1, near point 0
    _, contact = o.predict(q, demo.points_world_m[o.tau], holding=0)
    assert contact[1].max() == 0.9 and contact[0].max() == 0.0


def test_true_contact_follows_eqs_3_and_4():
    # One point 1 mm from the jaw midpoint (inside d_prox: evidence 1), the jaw closes at t = 1.
    T = 4
    pts = np.zeros((T, 1, 3))
    jaw = np.zeros((T, 1, 3, 3))
    jaw[:, 0, 2] = [0.001, 0.0, 0.0]  # pivot
    jaw[:, 0, 0] = jaw[:, 0, 1] = [0.001, 0.0, 0.0]  # tips: midpoint at 1 mm
    closed = np.array([[False], [True], [True], [False]])
    c = true_contact(pts, jaw, closed)
    alpha, gamma = 0.3, 0.8
    expect = [0.0, alpha, alpha + (1 - alpha) * alpha, gamma * (alpha + (1 - alpha) * alpha)]
    assert np.allclose(c[:, 0], expect, atol=1e-6)
