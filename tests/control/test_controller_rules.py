"""The controller rules added for closed-loop bimanual execution, on hand-made cases with known answers:
the grasp point at the middle of a contact plateau, assignment by proximity to the arms' ports, new-cluster gating
beside a held grasp, and a support set that never leaves the grasped region."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.control import ArmObservation, ContactFlowController, ContactFlowPrediction, ControllerConfig
from flowkit.control.gating import grasp_point
from flowkit.errors import ConfigError

MM = 1e-3
H = 6
JAW = 0.01
DOWN_R = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


def _arm(name, tip_m, *, closed=False, port=None, T=None):
    if T is None:
        T = np.eye(4)
        T[:3, :3] = DOWN_R
        T[:3, 3] = tip_m
    return ArmObservation(name=name, T_obj_tip=T, jaw_closed=closed, jaw_length_m=JAW,
                          remote_center_obj_m=None if port is None else np.asarray(port, float))


def _line(x0_mm, n, step_mm=1.0):
    return np.array([[(x0_mm + i * step_mm) * MM, 0.0, 0.0] for i in range(n)])


def _pred(q, contact, flow=None):
    K = q.shape[0]
    return ContactFlowPrediction(queries_m=q, flow_m=np.zeros((K, H, 3)) if flow is None else flow, contact=contact,
                                 valid=np.ones(K, bool), cloud_m=q, object_kind="tissue")


def test_grasp_point_is_the_middle_of_a_contact_plateau():
    q = _line(0, 7)
    c = np.array([0.2, 1.0, 1.0, 1.0, 1.0, 1.0, 0.3])  # plateau over queries 1..5 (Eq. 3's d_prox)
    assert grasp_point(np.arange(7), c) == 1  # without positions: the first of the tie
    assert grasp_point(np.arange(7), c, q) == 3  # with positions: the plateau's middle
    c2 = c.copy()
    c2[5] = 1.01
    assert grasp_point(np.arange(7), c2, q) == 5  # a clear maximum wins over the plateau


def test_a_cluster_goes_to_the_arm_whose_port_is_nearest_not_whose_jaw_is():
    q = _line(-2, 5)  # one cluster around x = 0
    c = np.zeros((5, H))
    c[:, 1:] = 0.9
    # psm2's jaw is parked nearer the cluster, but its port is on the far side.
    a1 = _arm("psm1", [0.03, 0.0, 0.02], port=[0.11, -0.06, 0.14])
    a2 = _arm("psm2", [-0.005, 0.0, 0.02], port=[-0.13, -0.06, 0.14])
    chunk = ContactFlowController(ControllerConfig(), ("psm1", "psm2")).step(_pred(q, c), [a1, a2])
    assert chunk.decisions["psm1"].action == "approach" and chunk.decisions["psm2"].action == "idle"
    # Without ports, proximity falls back to the jaw midpoints.
    a1n, a2n = (_arm(a.name, a.T_obj_tip[:3, 3]) for a in (a1, a2))
    chunk = ContactFlowController(ControllerConfig(), ("psm1", "psm2")).step(_pred(q, c), [a1n, a2n])
    assert chunk.decisions["psm2"].action == "approach"


def _holding_controller(q, c_grasp):
    """psm1 grasps the region around x = 0 (queries 0..4); returns the controller and psm1's grasp pose."""
    ctl = ContactFlowController(ControllerConfig(), ("psm1", "psm2"))
    a1 = _arm("psm1", [0.0, 0.0, 0.03], port=[0.11, -0.06, 0.14])
    a2 = _arm("psm2", [-0.06, 0.0, 0.03], port=[-0.11, -0.06, 0.14])
    chunk = ctl.step(_pred(q, c_grasp), [a1, a2])
    assert chunk.decisions["psm1"].action == "approach"
    return ctl, chunk.waypoints["psm1"][-1].T_obj_tip, a2


def test_the_rim_of_a_held_grasp_is_not_a_new_cluster_but_a_second_region_is():
    q = np.concatenate([_line(-2, 5), _line(6, 3), _line(-22, 5)])  # held 0..4, rim 5..7 (6-8 mm), far 8..12
    c0 = np.zeros((13, H))
    c0[:5, 1:] = 0.9
    ctl, T1, a2 = _holding_controller(q, c0)
    held = _arm("psm1", None, closed=True, port=[0.11, -0.06, 0.14], T=T1)
    # The held grasp's contact spreads to its rim over the horizon: psm2 must not go for it.
    c1 = c0.copy()
    c1[:5, :] = 0.9  # held: its region in contact now and ahead
    c1[5:8, 3:] = 0.8
    chunk = ctl.step(_pred(q, c1), [held, a2])
    assert chunk.decisions["psm1"].action == "track" and chunk.decisions["psm2"].action == "idle"
    # A region 20 mm away rises: psm2 (whose port is on that side) approaches it while psm1 keeps holding.
    c2 = c0.copy()
    c2[:5, :] = 0.9
    c2[8:13, 2:] = 0.9
    chunk = ctl.step(_pred(q, c2), [held, a2])
    assert chunk.decisions["psm1"].action == "track"
    assert chunk.decisions["psm2"].action == "approach"
    assert set(chunk.decisions["psm2"].support.tolist()) <= set(range(8, 13))


def test_a_holding_arm_releases_when_its_own_region_fades_even_if_another_grasp_reaches_nearby():
    q = np.concatenate([_line(-2, 5), _line(7, 2)])  # grasped 0..4 around x = 0; queries 5, 6 at 7-8 mm
    c0 = np.zeros((7, H))
    c0[:5, 1:] = 0.9
    ctl, T1, a2 = _holding_controller(q, c0)
    T_drift = T1.copy()
    T_drift[0, 3] += 3 * MM  # the jaw sits 3 mm off its grasp point: queries 5, 6 are within 6.5 mm of it
    held = _arm("psm1", None, closed=True, port=[0.11, -0.06, 0.14], T=T_drift)
    c = np.zeros((7, H))
    c[5:7] = 0.8  # another jaw's contact reaches them; psm1's own region has faded
    chunk = ctl.step(_pred(q, c), [held, a2])
    assert chunk.decisions["psm1"].action == "release"
    assert chunk.waypoints["psm1"][0].jaw == "open"
    # The same contact on psm1's own region keeps it holding.
    ctl2, _, a2 = _holding_controller(q, c0)
    c_own = c.copy()
    c_own[:5] = 0.8
    chunk = ctl2.step(_pred(q, c_own), [_arm("psm1", None, closed=True, port=[0.11, -0.06, 0.14], T=T_drift), a2])
    assert chunk.decisions["psm1"].action == "track"


def test_a_needle_cloud_without_a_readable_tangent_keeps_the_arm_hinge():
    from flowkit.control.orientation import needle_grasp_rotation

    cloud = np.zeros((8, 3))  # every point coincides: no tangent
    R_cur = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    R = needle_grasp_rotation(cloud, np.zeros(3), up_dir=np.array([0.0, 0.0, 1.0]), R_current=R_cur)
    assert np.allclose(R[:, 2], [0, 0, -1]) and np.allclose(R[:, 0], [0, 1, 0])
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_contact_from_another_jaw_at_the_edge_of_the_grasped_region_does_not_hold_the_arm():
    """Both arms hold during a handover: the receiver's contact keeps one query of the provider's grasped region at
    0.5, 5.7 mm from the provider's jaw; beyond d_prox (hold_radius_m) that does not hold the provider. With the
    provider holding alone, all contact is its own and the same query keeps it holding."""
    q = np.concatenate([_line(-2, 5), _line(5.7, 1), _line(-22, 5)])  # A: 0..4 around 0, query 5, B: 6..10
    c0 = np.zeros((11, H))
    c0[:5, 1:] = 0.9
    ctl, T1, a2 = _holding_controller(q, c0)
    held1 = _arm("psm1", None, closed=True, port=[0.11, -0.06, 0.14], T=T1)
    alone = np.zeros((11, H))
    alone[5] = 0.5
    import copy

    ctl_alone = copy.deepcopy(ctl)
    assert ctl_alone.step(_pred(q, alone), [held1, a2]).decisions["psm1"].action == "track"
    c1 = c0.copy()
    c1[:5, :] = 0.9
    c1[6:11, 2:] = 0.9  # region B rises: psm2 approaches it
    chunk = ctl.step(_pred(q, c1), [held1, a2])
    assert chunk.decisions["psm2"].action == "approach"
    held2 = _arm("psm2", None, closed=True, port=[-0.11, -0.06, 0.14], T=chunk.waypoints["psm2"][-1].T_obj_tip)
    c2 = np.zeros((11, H))
    c2[5] = 0.5
    c2[6:11] = 0.9
    chunk = ctl.step(_pred(q, c2), [held1, held2])
    assert chunk.decisions["psm1"].action == "release" and chunk.decisions["psm2"].action == "track"

def test_rotation_prior_shrinks_the_turn_of_a_small_support_and_keeps_its_centroid_motion():
    from scipy.spatial.transform import Rotation

    from flowkit.control.controller import shrink_rotation

    q = np.array([[0.003, 0.0, 0.0], [-0.003, 0.0, 0.0], [0.0, 0.003, 0.0], [0.0, -0.003, 0.0]])  # r = 3 mm
    w = np.ones(4)
    p = np.array([0.0, 0.0, 0.01])
    dR = Rotation.from_rotvec([0.0, 0.0, 0.2]).as_matrix()
    du = np.array([0.001, 0.002, 0.0])
    dR_s, du_s = shrink_rotation(dR, du, q, w, p, prior_m=0.003)  # r^2 / (r^2 + l^2) = 1/2
    np.testing.assert_allclose(Rotation.from_matrix(dR_s).as_rotvec(), [0.0, 0.0, 0.1], atol=1e-12)
    c = q.mean(axis=0)
    np.testing.assert_allclose(p + du_s + dR_s @ (c - p), p + du + dR @ (c - p), atol=1e-12)  # same centroid
    dR_0, du_0 = shrink_rotation(np.eye(3), du, q, w, p, prior_m=0.003)
    np.testing.assert_allclose(dR_0, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(du_0, du, atol=1e-12)  # a pure translation is untouched


def test_release_confirmations_ride_over_one_low_prediction_and_release_on_the_second():
    q = _line(-2, 5)
    c_grasp = np.zeros((5, H))
    c_grasp[:, 1:] = 0.9
    ctl = ContactFlowController(ControllerConfig(release_confirmations=2), ("psm1",))
    chunk = ctl.step(_pred(q, c_grasp), [_arm("psm1", [0.0, 0.0, 0.03], port=[0.11, -0.06, 0.14])])
    assert chunk.decisions["psm1"].action == "approach"
    held = _arm("psm1", None, closed=True, port=[0.11, -0.06, 0.14], T=chunk.waypoints["psm1"][-1].T_obj_tip)
    low = np.zeros((5, H))
    # One low prediction: hold still with the jaws closed; contact back: track; two low in a row: release.
    for c, action in ((low, "track"), (c_grasp, "track"), (low, "track"), (low, "release")):
        chunk = ctl.step(_pred(q, c), [held])
        assert chunk.decisions["psm1"].action == action
    # The default (1) is the paper's rule: the first low prediction releases.
    ctl1 = ContactFlowController(ControllerConfig(), ("psm1",))
    ctl1.step(_pred(q, c_grasp), [_arm("psm1", [0.0, 0.0, 0.03], port=[0.11, -0.06, 0.14])])
    assert ctl1.step(_pred(q, low), [held]).decisions["psm1"].action == "release"
    with pytest.raises(ConfigError):
        ControllerConfig(release_confirmations=0)


def test_a_release_window_keeps_a_grasp_whose_contact_returns_within_it():
    q = _line(-2, 5)
    c_grasp = np.zeros((5, H))
    c_grasp[:, 1:] = 0.9
    port = [0.11, -0.06, 0.14]
    late = np.zeros((5, H))
    late[:, 5] = 0.9  # contact low over the chunk (replan_steps = 4), back at step 6 of 6
    for window, action in ((0, "release"), (5, "release"), (6, "track")):
        ctl = ContactFlowController(ControllerConfig(release_window_steps=window), ("psm1",))
        chunk = ctl.step(_pred(q, c_grasp), [_arm("psm1", [0.0, 0.0, 0.03], port=port)])
        held = _arm("psm1", None, closed=True, port=port, T=chunk.waypoints["psm1"][-1].T_obj_tip)
        assert ctl.step(_pred(q, late), [held]).decisions["psm1"].action == action, window
    # Still holding (window 6): a prediction low over the whole horizon releases.
    assert ctl.step(_pred(q, np.zeros((5, H))), [held]).decisions["psm1"].action == "release"
    with pytest.raises(ConfigError, match="release_window_steps"):
        ControllerConfig(release_window_steps=-1)


def test_two_fragments_of_one_region_send_one_arm_not_two():
    # Queries sparser than r_c (6 mm): one contact region near x = +19 mm splits into two clusters 6.2 mm apart
    # (bimanual_reveal seed 900001 sent both arms to the same lip this way); a region 38 mm away is a second grasp.
    frag_a = np.array([[19.0, -12.6, 0.0], [19.0, -16.0, 0.0], [15.0, -12.6, 0.0]]) * MM
    frag_b = np.array([[18.9, -6.4, 0.0], [18.9, -5.0, 0.0]]) * MM
    far = np.array([[-19.0, -6.0, 0.0], [-19.0, 0.0, 0.0]]) * MM
    q = np.vstack([frag_a, frag_b, far])
    c = np.zeros((len(q), H))
    c[[0, 3], 1:] = 0.9  # the two fragments' best queries, 6.2 mm apart
    c[[1, 2, 4], 1:] = 0.6
    ports = {"psm1": [0.11, -0.06, 0.14], "psm2": [-0.13, -0.06, 0.14]}
    arms = [_arm("psm1", [0.03, 0.0, 0.02], port=ports["psm1"]), _arm("psm2", [-0.03, 0.0, 0.02], port=ports["psm2"])]
    cfg = ControllerConfig(min_cluster_size=1)
    chunk = ContactFlowController(cfg, ("psm1", "psm2")).step(_pred(q, c), arms)
    d1, d2 = chunk.decisions["psm1"], chunk.decisions["psm2"]
    assert d1.action == "approach" and d2.action == "idle"
    assert d1.grasp_index in (0, 3)
    assert {0, 3} <= set(d1.engaged.tolist())  # the merged fragment belongs to that grasp
    # With the far region in contact too, the second arm takes it.
    c[[5, 6], 1:] = 0.8
    chunk = ContactFlowController(cfg, ("psm1", "psm2")).step(_pred(q, c), arms)
    assert chunk.decisions["psm1"].grasp_index in (0, 3)
    assert chunk.decisions["psm2"].action == "approach" and chunk.decisions["psm2"].grasp_index in (5, 6)


def test_merge_close_clusters_by_hand():
    from flowkit.control.gating import merge_close_clusters

    pts = np.array([[0.0, 0, 0], [5.0, 0, 0], [20.0, 0, 0], [8.0, 0, 0]]) * MM
    contact = np.array([0.6, 0.9, 0.7, 0.5])
    clusters = [np.array([0]), np.array([1]), np.array([2]), np.array([3])]
    out, g = merge_close_clusters(clusters, [0, 1, 2, 3], pts, contact, 9.5 * MM)
    # 1 (contact 0.9) keeps its grasp point and absorbs 0 (5 mm) and 3 (3 mm); 2 is 15 mm away.
    assert g == [1, 2]
    assert [o.tolist() for o in out] == [[0, 1, 3], [2]]
    out, g = merge_close_clusters(clusters, [0, 1, 2, 3], pts, contact, 2.0 * MM)
    assert g == [0, 1, 2, 3]  # nothing within 2 mm


def test_the_follow_check_flags_a_grasped_object_that_stays_behind_its_jaw():
    # A grasp on a 5-query line; then the jaw is carried 12 mm up. Queries carried with it: follows. Queries left
    # where they were (a perception that lost the lifted needle): object_follows is False, with both distances.
    q = _line(-2, 5)
    c = np.zeros((5, H))
    c[:, 1:] = 0.9
    port = [0.11, -0.06, 0.14]
    lift = np.array([0.0, 0.0, 0.012])
    for carried, follows in ((True, True), (False, False)):
        ctl = ContactFlowController(ControllerConfig(release_window_steps=H), ("psm1",))
        chunk = ctl.step(_pred(q, c), [_arm("psm1", [0.0, 0.0, 0.03], port=port)])
        T = chunk.waypoints["psm1"][-1].T_obj_tip
        first = ctl.step(_pred(q, c), [_arm("psm1", None, closed=True, port=port, T=T)]).decisions["psm1"]
        assert first.action == "track" and first.jaw_moved_m == 0.0 and first.object_follows
        T_up = T.copy()
        T_up[:3, 3] += lift
        d = ctl.step(_pred(q + lift if carried else q, c),
                     [_arm("psm1", None, closed=True, port=port, T=T_up)]).decisions["psm1"]
        assert d.action == "track" and d.jaw_moved_m == pytest.approx(0.012)
        assert d.object_moved_m == pytest.approx(0.012 if carried else 0.0, abs=1e-9)
        assert d.object_follows is follows
    # Below follow_check_m nothing is judged; 0 disables the check.
    ctl = ContactFlowController(ControllerConfig(release_window_steps=H, follow_check_m=0.0), ("psm1",))
    chunk = ctl.step(_pred(q, c), [_arm("psm1", [0.0, 0.0, 0.03], port=port)])
    T = chunk.waypoints["psm1"][-1].T_obj_tip
    ctl.step(_pred(q, c), [_arm("psm1", None, closed=True, port=port, T=T)])
    T_up = T.copy()
    T_up[:3, 3] += lift
    assert ctl.step(_pred(q, c), [_arm("psm1", None, closed=True, port=port, T=T_up)]).decisions["psm1"].object_follows
    with pytest.raises(ConfigError, match="follow_min_ratio"):
        ControllerConfig(follow_min_ratio=0.0)
