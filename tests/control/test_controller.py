"""ContactFlowController's state machine on hand-made contact sequences (single grasp, two arms, handover)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flowkit.control import (
    ArmObservation,
    ContactFlowController,
    ContactFlowPrediction,
    ControllerConfig,
)
from flowkit.errors import InputError

MM = 1e-3
H = 6
JAW = 0.01
DOWN_R = np.column_stack([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


def _grid(cx: float = 0.0, n: int = 5, spacing: float = 2 * MM) -> np.ndarray:
    g = (np.arange(n) - n // 2) * spacing
    return np.array([[cx + i, j, 0.0] for i in g for j in g])


def _pose(tip_m, R=DOWN_R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tip_m
    return T


def _arm(name: str, tip_m, closed: bool = False, R=DOWN_R) -> ArmObservation:
    return ArmObservation(name=name, T_obj_tip=_pose(np.asarray(tip_m, float), R), jaw_closed=closed, jaw_length_m=JAW)


def _arm_at(name: str, T: np.ndarray, closed: bool) -> ArmObservation:
    return ArmObservation(name=name, T_obj_tip=T, jaw_closed=closed, jaw_length_m=JAW)


def _pred(q, contact, flow=None, kind="tissue", cloud=None, valid=None) -> ContactFlowPrediction:
    K = q.shape[0]
    return ContactFlowPrediction(
        queries_m=q, flow_m=np.zeros((K, H, 3)) if flow is None else flow, contact=contact,
        valid=np.ones(K, bool) if valid is None else valid, cloud_m=q if cloud is None else cloud, object_kind=kind,
    )


def _labels(chunk, arm):
    return [w.label for w in chunk.waypoints[arm]], [w.jaw for w in chunk.waypoints[arm]]


# --- single arm: onset -> approach -> track -> release -> idle -------------------------------------------


def test_single_grasp_onset_then_track_then_release():
    cfg = ControllerConfig()
    ctl = ContactFlowController(cfg, ("psm1",))
    q = _grid()
    centre = 12  # the query at the origin
    contact = np.zeros((25, H))
    contact[centre, 2:] = 0.8  # rises at horizon index 2
    contact[[7, 11, 13, 17], 3:] = 0.6
    contact[0, :] = 0.3  # below tau_on: never gates
    flow = np.zeros((25, H, 3))
    flow[:, 2] = [0.0, 0.0, 1 * MM]  # where the grasp point is predicted to be at the onset step
    arm = _arm("psm1", [0.02, 0.0, 0.03])

    c1 = ctl.step(_pred(q, contact, flow), [arm])
    d = c1.decisions["psm1"]
    assert (d.action, d.mode_after, d.onset_step, d.grasp_index) == ("approach", "holding", 2, centre)
    assert sorted(d.support.tolist()) == [centre]  # only the centre exceeds tau_on at index 2
    np.testing.assert_allclose(d.grasp_point_m, [0.0, 0.0, 1 * MM])
    assert _labels(c1, "psm1") == (["approach", "descend", "grasp"], ["open", None, "close"])
    pre, grasp, dwell = (w.T_obj_tip for w in c1.waypoints["psm1"])
    # flat tissue, no shaft: z straight down, jaw midpoint on the point, pre-grasp 10 mm further back
    np.testing.assert_allclose(grasp[:3, 2], [0, 0, -1.0], atol=1e-12)
    np.testing.assert_allclose(grasp[:3, 3], [0, 0, 1 * MM + JAW / 2], atol=1e-12)
    np.testing.assert_allclose(pre[:3, 3], [0, 0, 1 * MM + JAW / 2 + cfg.approach_standoff_m], atol=1e-12)
    np.testing.assert_array_equal(dwell, grasp)
    np.testing.assert_allclose(grasp[:3, 0], [1.0, 0, 0], atol=1e-12)  # the arm's own hinge: no wrist turn
    assert [w.duration_s for w in c1.waypoints["psm1"]] == [cfg.approach_duration_s, cfg.descend_duration_s, cfg.close_duration_s]
    assert ctl.mode("psm1") == "holding"

    # Held: the object is predicted to rise 2 mm per step -> the tip follows, orientation unchanged.
    q2 = q + [0, 0, 1 * MM]
    T_t = grasp.copy()
    contact2 = np.zeros((25, H))
    contact2[[centre, 7, 11, 13, 17]] = 0.9
    flow2 = np.zeros((25, H, 3))
    flow2[:, :, 2] = (np.arange(1, H + 1) * 2 * MM)[None]
    c2 = ctl.step(_pred(q2, contact2, flow2), [_arm_at("psm1", T_t, True)])
    d2 = c2.decisions["psm1"]
    assert d2.action == "track" and sorted(d2.support.tolist()) == sorted([centre, 7, 11, 13, 17])
    assert len(c2.waypoints["psm1"]) == cfg.replan_steps
    for h, w in enumerate(c2.waypoints["psm1"], start=1):
        np.testing.assert_allclose(w.T_obj_tip[:3, 3], T_t[:3, 3] + [0, 0, 2 * MM * h], atol=1e-12)
        np.testing.assert_allclose(w.T_obj_tip[:3, :3], DOWN_R, atol=1e-9)
        assert w.jaw is None and w.duration_s == pytest.approx(1 / 15)
    assert not d2.rank_deficient and d2.fit_residual_m < 1e-12

    # Contact fades (0.4 < tau_off = tau_on = 0.5): release, then retreat along -z of the tip.
    contact3 = np.where(contact2 > 0, 0.4, 0.0)
    c3 = ctl.step(_pred(q2, contact3), [_arm_at("psm1", T_t, True)])
    assert c3.decisions["psm1"].action == "release" and ctl.mode("psm1") == "free"
    assert _labels(c3, "psm1") == (["release", "retreat"], ["open", None])
    np.testing.assert_allclose(c3.waypoints["psm1"][1].T_obj_tip[:3, 3], T_t[:3, 3] + [0, 0, cfg.release_retreat_m])

    # No contact above tau_on, free: hold still for one chunk.
    c4 = ctl.step(_pred(q2, contact3), [_arm_at("psm1", c3.waypoints["psm1"][1].T_obj_tip, False)])
    assert c4.decisions["psm1"].action == "idle"
    assert _labels(c4, "psm1") == (["idle"], [None])
    np.testing.assert_array_equal(c4.waypoints["psm1"][0].T_obj_tip, c3.waypoints["psm1"][1].T_obj_tip)


def test_tracking_recovers_a_predicted_rotation_about_the_grasp():
    ctl = ContactFlowController(ControllerConfig(), ("psm1",))
    q = _grid()
    ctl._state["psm1"].mode = "holding"  # as after an approach chunk
    T_t = _pose([0.0, 0.0, JAW / 2])
    contact = np.full((25, H), 0.9)
    flow = np.zeros((25, H, 3))
    angles = np.deg2rad(5.0) * np.arange(1, H + 1)
    for h in range(H):
        flow[:, h] = q @ Rotation.from_rotvec([angles[h], 0, 0]).as_matrix().T - q  # about x through the origin
    chunk = ctl.step(_pred(q, contact, flow), [_arm_at("psm1", T_t, True)])
    for h, w in enumerate(chunk.waypoints["psm1"]):
        Rx = Rotation.from_rotvec([angles[h], 0, 0]).as_matrix()
        np.testing.assert_allclose(w.T_obj_tip[:3, :3], Rx @ DOWN_R, atol=1e-9)  # R_cmd = dR R_t
        np.testing.assert_allclose(w.T_obj_tip[:3, 3], Rx @ T_t[:3, 3], atol=1e-12)  # the tip swings with it


def test_zero_weights_at_a_step_hold_the_previous_waypoint():
    ctl = ContactFlowController(ControllerConfig(), ("psm1",))
    q = _grid()
    ctl._state["psm1"].mode = "holding"
    contact = np.zeros((25, H))
    contact[12, 0] = 0.9  # support exists now, but no contact predicted after the next step
    flow = np.zeros((25, H, 3))
    flow[:, :, 0] = 1 * MM
    chunk = ctl.step(_pred(q, contact, flow), [_arm_at("psm1", _pose([0, 0, JAW / 2]), True)])
    poses = [w.T_obj_tip for w in chunk.waypoints["psm1"]]
    assert chunk.decisions["psm1"].held_steps == 3
    for T in poses[1:]:
        np.testing.assert_array_equal(T, poses[0])
    np.testing.assert_allclose(poses[0][:3, 3], [1 * MM, 0, JAW / 2], atol=1e-12)


# --- hysteresis ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("tau_off", "expected"), [(None, "release"), (0.3, "track")])
def test_tau_off_hysteresis_keeps_a_grasp_through_a_dip(tau_off, expected):
    ctl = ContactFlowController(ControllerConfig(tau_on=0.5, tau_off=tau_off), ("psm1",))
    q = _grid()
    contact = np.zeros((25, H))
    contact[12] = 0.9
    ctl.step(_pred(q, contact), [_arm("psm1", [0.0, 0.0, 0.03])])
    assert ctl.mode("psm1") == "holding"
    dip = np.where(contact > 0, 0.4, 0.0)  # between tau_off = 0.3 and tau_on = 0.5
    chunk = ctl.step(_pred(q, dip), [_arm_at("psm1", _pose([0, 0, JAW / 2]), True)])
    assert chunk.decisions["psm1"].action == expected


def test_contact_between_the_thresholds_does_not_start_a_grasp():
    ctl = ContactFlowController(ControllerConfig(tau_on=0.5, tau_off=0.3), ("psm1",))
    contact = np.full((25, H), 0.4)
    chunk = ctl.step(_pred(_grid(), contact), [_arm("psm1", [0.0, 0.0, 0.03])])
    assert chunk.decisions["psm1"].action == "idle" and ctl.mode("psm1") == "free"


def test_invalid_queries_never_gate():
    ctl = ContactFlowController(ControllerConfig(), ("psm1",))
    contact = np.zeros((25, H))
    contact[12] = 0.9
    valid = np.ones(25, bool)
    valid[12] = False
    chunk = ctl.step(_pred(_grid(), contact, valid=valid), [_arm("psm1", [0.0, 0.0, 0.03])])
    assert chunk.decisions["psm1"].action == "idle"


# --- bimanual --------------------------------------------------------------------------------------------


def _two_patches():
    q = np.concatenate([_grid(-20 * MM, 3), _grid(20 * MM, 3)])  # queries 0-8 at x = -20 mm, 9-17 at +20 mm
    contact = np.zeros((18, H))
    contact[4, 1:] = 0.8  # centre of the left patch
    contact[13, 1:] = 0.7  # centre of the right patch
    return q, contact


@pytest.mark.parametrize("swap", [False, True])
def test_two_clusters_go_to_the_nearest_arms(swap):
    q, contact = _two_patches()
    left, right = [-25 * MM, 0, 0.03], [25 * MM, 0, 0.03]
    if swap:
        left, right = right, left
    ctl = ContactFlowController(ControllerConfig(), ("psm1", "psm2"))
    chunk = ctl.step(_pred(q, contact), [_arm("psm1", left), _arm("psm2", right)])
    g1, g2 = chunk.decisions["psm1"].grasp_index, chunk.decisions["psm2"].grasp_index
    assert (g1, g2) == ((13, 4) if swap else (4, 13))
    assert all(chunk.decisions[n].action == "approach" for n in ("psm1", "psm2"))


def test_one_cluster_two_arms_only_the_nearer_arm_moves():
    q, contact = _two_patches()
    contact[13] = 0.0
    ctl = ContactFlowController(ControllerConfig(), ("psm1", "psm2"))
    chunk = ctl.step(_pred(q, contact), [_arm("psm1", [30 * MM, 0, 0.03]), _arm("psm2", [-10 * MM, 0, 0.03])])
    assert chunk.decisions["psm1"].action == "idle"
    assert chunk.decisions["psm2"].action == "approach" and chunk.decisions["psm2"].grasp_index == 4


def _needle():
    deg = np.arange(0.0, 181.0, 12.0)  # 16 queries every 12 deg on a 12 mm arc: 2.5 mm apart
    q = np.stack([0.012 * np.cos(np.deg2rad(deg)), 0.012 * np.sin(np.deg2rad(deg)), np.zeros(deg.size)], axis=1)
    fine = np.arange(0.0, 181.0, 2.0)
    cloud = np.stack([0.012 * np.cos(np.deg2rad(fine)), 0.012 * np.sin(np.deg2rad(fine)), np.zeros(fine.size)], axis=1)
    return q, cloud


def test_handover_receiver_closes_before_provider_releases():
    q, cloud = _needle()
    K = q.shape[0]
    ctl = ContactFlowController(ControllerConfig(), ("provider", "receiver"))
    provider_end, receiver_end = [0, 1, 2], [13, 14, 15]
    prov = _arm("provider", q[1] + [0, 0, 0.02])
    recv = _arm("receiver", q[14] + [0, 0, 0.03])

    # 1) Only the provider's end is predicted to be grasped: the provider approaches it, the receiver waits.
    c = np.zeros((K, H))
    c[provider_end] = 0.9
    c[1] = 0.95
    ch = ctl.step(_pred(q, c, kind="needle", cloud=cloud), [prov, recv])
    assert ch.decisions["provider"].action == "approach" and ch.decisions["provider"].grasp_index == 1
    assert ch.decisions["receiver"].action == "idle"
    T_prov = ch.waypoints["provider"][1].T_obj_tip
    np.testing.assert_allclose(T_prov[:3, 3] + JAW / 2 * T_prov[:3, 2], q[1], atol=1e-12)
    # needle: hinge along the local tangent (the arc's tangent at q[1] is (-sin 12, cos 12, 0)), from above
    tangent = np.array([-np.sin(np.deg2rad(12.0)), np.cos(np.deg2rad(12.0)), 0.0])
    assert abs(T_prov[:3, 0] @ tangent) > 0.99
    np.testing.assert_allclose(T_prov[:3, 2], [0, 0, -1.0], atol=1e-9)
    prov = _arm_at("provider", T_prov, True)

    # 2) The provider's contact stays high and the receiver's end rises: the receiver approaches and closes
    #    on it while the provider tracks its own end only.
    c = np.zeros((K, H))
    c[provider_end] = 0.9
    c[receiver_end, 2:] = 0.8
    c[14, 2:] = 0.85
    ch = ctl.step(_pred(q, c, kind="needle", cloud=cloud), [prov, recv])
    assert ch.decisions["provider"].action == "track"
    assert sorted(ch.decisions["provider"].support.tolist()) == provider_end
    dr = ch.decisions["receiver"]
    assert dr.action == "approach" and dr.grasp_index == 14 and dr.onset_step == 2
    assert sorted(dr.support.tolist()) == receiver_end
    assert [w.jaw for w in ch.waypoints["receiver"]] == ["open", None, "close"]
    recv = _arm_at("receiver", ch.waypoints["receiver"][2].T_obj_tip, True)

    # 3) Both hold: disjoint support sets, both track.
    c = np.zeros((K, H))
    c[provider_end] = 0.9
    c[receiver_end] = 0.9
    ch = ctl.step(_pred(q, c, kind="needle", cloud=cloud), [prov, recv])
    assert [ch.decisions[n].action for n in ("provider", "receiver")] == ["track", "track"]
    assert set(ch.decisions["provider"].support.tolist()).isdisjoint(ch.decisions["receiver"].support.tolist())

    # 4) The provider's contact falls: it releases, the receiver keeps tracking.
    c[provider_end] = 0.1
    ch = ctl.step(_pred(q, c, kind="needle", cloud=cloud), [prov, recv])
    assert ch.decisions["provider"].action == "release" and ch.decisions["receiver"].action == "track"
    assert (ctl.mode("provider"), ctl.mode("receiver")) == ("free", "holding")


def test_a_holding_arms_queries_are_not_gated_for_the_free_arm():
    q, contact = _two_patches()
    contact[13] = 0.0  # only the left patch has contact
    ctl = ContactFlowController(ControllerConfig(), ("psm1", "psm2"))
    ctl.step(_pred(q, contact), [_arm("psm1", [-22 * MM, 0, 0.03]), _arm("psm2", [0.0, 0, 0.03])])
    assert ctl.mode("psm1") == "holding"
    # psm1 holds the left patch; psm2 is free and nearer nothing else: it must not grab psm1's cluster.
    contact[4] = 0.8
    ch = ctl.step(_pred(q, contact), [_arm_at("psm1", _pose(q[4] - [0, 0, -JAW / 2]), True), _arm("psm2", [0.0, 0, 0.03])])
    assert ch.decisions["psm1"].action == "track" and ch.decisions["psm2"].action == "idle"


def test_collinear_needle_support_is_flagged_and_finite():
    line = np.stack([np.arange(-4, 5) * 1.5 * MM, np.zeros(9), np.zeros(9)], axis=1)
    ctl = ContactFlowController(ControllerConfig(), ("psm1",))
    ctl._state["psm1"].mode = "holding"
    flow = np.zeros((9, H, 3))
    flow[:, :, 1] = 1 * MM
    chunk = ctl.step(_pred(line, np.full((9, H), 0.9), flow, kind="needle"), [_arm_at("psm1", _pose([0, 0, JAW / 2]), True)])
    d = chunk.decisions["psm1"]
    assert d.action == "track" and d.rank_deficient
    for w in chunk.waypoints["psm1"]:
        assert np.all(np.isfinite(w.T_obj_tip))
        np.testing.assert_allclose(w.T_obj_tip[:3, :3], DOWN_R, atol=1e-12)  # a pure shift: no rotation


# --- input errors, reset ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["queries_m", "flow_m", "contact", "cloud_m"])
def test_nan_in_the_prediction_raises_input_error_naming_the_field(field):
    q = _grid()
    kw = {"queries_m": q.copy(), "flow_m": np.zeros((25, H, 3)), "contact": np.zeros((25, H)), "cloud_m": q.copy()}
    kw[field].reshape(-1)[3] = np.nan
    with pytest.raises(InputError, match=f"ContactFlowPrediction.{field}"):
        ContactFlowPrediction(valid=np.ones(25, bool), object_kind="tissue", **kw)


def test_bad_prediction_shapes_and_kind_raise():
    q = _grid()
    with pytest.raises(InputError, match="shapes disagree"):
        ContactFlowPrediction(queries_m=q, flow_m=np.zeros((25, H, 3)), contact=np.zeros((24, H)),
                              valid=np.ones(25, bool), cloud_m=q, object_kind="tissue")
    with pytest.raises(InputError, match="object_kind"):
        _pred(q, np.zeros((25, H)), kind="suture")


def test_missing_arm_observation_raises():
    ctl = ContactFlowController(ControllerConfig(), ("psm1", "psm2"))
    with pytest.raises(InputError, match="psm2"):
        ctl.step(_pred(_grid(), np.zeros((25, H))), [_arm("psm1", [0, 0, 0.03])])


def test_reset_returns_every_arm_to_free():
    ctl = ContactFlowController(ControllerConfig(), ("psm1",))
    contact = np.zeros((25, H))
    contact[12] = 0.9
    ctl.step(_pred(_grid(), contact), [_arm("psm1", [0.0, 0.0, 0.03])])
    assert ctl.mode("psm1") == "holding"
    ctl.reset()
    assert ctl.mode("psm1") == "free"


def test_approach_tilts_toward_the_arms_shaft():
    from flowkit.control.orientation import approach_axis

    cfg = ControllerConfig(approach_tilt=0.35)
    ctl = ContactFlowController(cfg, ("psm1",))
    contact = np.zeros((25, H))
    contact[12] = 0.9
    shaft = np.array([0.6, 0.0, -0.8])
    arm = ArmObservation(name="psm1", T_obj_tip=_pose([0.0, 0.0, 0.03]), jaw_closed=False, jaw_length_m=JAW,
                         shaft_dir_obj=2.0 * shaft)  # normalised on construction
    grasp = ctl.step(_pred(_grid(), contact), [arm]).waypoints["psm1"][1].T_obj_tip
    np.testing.assert_allclose(grasp[:3, 2], approach_axis(np.array([0, 0, 1.0]), shaft, 0.35), atol=1e-12)
    np.testing.assert_allclose(grasp[:3, 3] + JAW / 2 * grasp[:3, 2], [0, 0, 0], atol=1e-12)


def test_bad_arm_observation_raises_input_error():
    with pytest.raises(InputError, match="T_obj_tip"):
        ArmObservation(name="psm1", T_obj_tip=np.eye(3), jaw_closed=False, jaw_length_m=JAW)
    with pytest.raises(InputError, match="jaw_length_m"):
        ArmObservation(name="psm1", T_obj_tip=np.eye(4), jaw_closed=False, jaw_length_m=0.0)
    with pytest.raises(InputError, match="shaft_dir_obj"):
        ArmObservation(name="psm1", T_obj_tip=np.eye(4), jaw_closed=False, jaw_length_m=JAW, shaft_dir_obj=np.zeros(3))


def test_min_cluster_size_skips_to_the_first_step_with_a_big_enough_cluster():
    ctl = ContactFlowController(ControllerConfig(min_cluster_size=3, cluster_radius_m=0.003), ("psm1",))
    q = _grid()
    contact = np.zeros((25, H))
    contact[0, 0:] = 0.9  # a lone corner query from index 0: too small a cluster
    contact[[11, 12, 13], 3:] = 0.8  # three neighbours from index 3
    contact[12, 3:] = 0.85
    d = ctl.step(_pred(q, contact), [_arm("psm1", [0.0, 0.0, 0.03])]).decisions["psm1"]
    assert (d.action, d.onset_step, d.grasp_index) == ("approach", 3, 12)
    assert sorted(d.support.tolist()) == [11, 12, 13]
    ctl.reset()
    contact[[11, 13]] = 0.0
    assert ctl.step(_pred(q, contact), [_arm("psm1", [0.0, 0.0, 0.03])]).decisions["psm1"].action == "idle"
