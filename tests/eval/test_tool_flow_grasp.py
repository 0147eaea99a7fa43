"""Tool Flow's Table II rule at decision states, on hand-made predictions with known answers: the closing step, the
closest-approach fallback, the grasping arm only (needle_handover) or both arms (bimanual_reveal), and the queries
its generator is run on (the jaw midpoints, in the checkpoint's tool order)."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.eval.grasp import (
    SimDecisionState,
    ToolFlowPrediction,
    method_grasp_selection,
    predict_tool_flow,
    tool_flow_selection,
)
from flowkit.eval.methods import Method
from flowkit.train.evaluation import DecisionState
from flowkit.train.metrics import tool_flow_decision_grasp_point

MM = 1e-3


def _line_queries(n: int = 11) -> np.ndarray:
    """(n, 3) object queries at x = 0, 1, ..., n-1 mm on the x axis."""
    q = np.zeros((n, 3))
    q[:, 0] = np.arange(n) * MM
    return q


def _state(task: str, arm: str, truth_m, queries_m, *, tools: dict, valid=None, circle=None) -> SimDecisionState:
    valid = np.ones(len(queries_m), bool) if valid is None else valid
    obs = SimpleNamespace(queries_obj_m=queries_m, query_valid=valid,
                          cloud_prev_obj_m=np.zeros((4, 3)), cloud_obj_m=np.zeros((4, 3)), cloud_prev_count=4,
                          cloud_count=4)
    st = DecisionState(episode=900000, row=-1, frame=20, arm=arm, task=task, grasp_point_m=np.asarray(truth_m, float),
                       needle_circle=circle)
    return SimDecisionState(state=st, observation=obs, points_world_m=np.zeros((1, 3)),
                            tool_midpoints_obj_m={a: np.asarray(p, float) for a, p in tools.items()})


def _prediction(tools_to_arms, starts_m, steps_m, closures) -> ToolFlowPrediction:
    """Tool i starts at ``starts_m[i]`` and is at ``starts_m[i] + steps_m[i][h]`` after step h + 1."""
    q = np.asarray(starts_m, float)
    return ToolFlowPrediction(tools_to_arms=list(tools_to_arms), queries_obj_m=q,
                              flow_m=np.asarray(steps_m, float), closure=np.asarray(closures, float))


def test_the_decision_rule_closes_at_the_first_predicted_closing_step_else_at_the_closest_approach():
    pts = _line_queries()
    pos = np.array([[1.0, 0, 5], [2.0, 0, 3], [3.0, 0, 1], [4.0, 0, 2]]) * MM  # approaches to 1 mm, then rises
    j, p, closing = tool_flow_decision_grasp_point(pos, [0.1, 0.2, 0.6, 0.9], pts)
    assert (j, closing) == (2, True) and np.allclose(p, [3 * MM, 0, 0])  # closure 0.6 > 0.5 first at j = 2
    # never above 0.5: the point nearest the predicted trajectory (step 3, z = 1 mm), not the step-H position (x = 4)
    j, p, closing = tool_flow_decision_grasp_point(pos, [0.1, 0.2, 0.3, 0.5], pts)
    assert (j, closing) == (2, False) and np.allclose(p, [3 * MM, 0, 0])
    assert tool_flow_decision_grasp_point(pos, np.zeros(4), np.full((3, 3), np.nan)) is None  # no candidate


def test_tool_flow_at_a_decision_state_scores_the_query_nearest_the_closing_position():
    q = _line_queries()
    start = np.array([0.0, 0.0, 5.0]) * MM
    steps = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.4, 0, 0], [4.0, 0, 0]]) * MM  # x = 3.4 mm at the closing step
    pred = _prediction(["psm1"], [start], [steps], [[0.0, 0.3, 0.8, 0.9]])
    ds = _state("single_reveal", "psm1", [4 * MM, 0, 0], q, tools={"psm1": start, "psm2": [1.0, 1.0, 1.0]})
    sel = method_grasp_selection("tool_flow", ds, pred, seed=0, top_k=5)
    np.testing.assert_allclose(sel.points_obj_m, [[3 * MM, 0, 0]])
    assert sel.error_mm == pytest.approx(1.0)  # Euclidean for tissue, as every rule
    d = sel.detail["tool_flow"]
    assert d["arms"] == ["psm1"] and d["steps"] == [2] and d["closing"] == [True]
    assert d["jaw_to_truth_mm"] == pytest.approx(math.hypot(4.0, 5.0))  # the jaw at the decision frame
    # an invalid query (padding) is never chosen: the next nearest valid one is
    valid = np.ones(len(q), bool)
    valid[3] = False
    ds_pad = _state("single_reveal", "psm1", [4 * MM, 0, 0], q, tools={"psm1": start}, valid=valid)
    sel = tool_flow_selection(ds_pad, pred)
    np.testing.assert_allclose(sel.points_obj_m, [[4 * MM, 0, 0]])
    assert sel.error_mm == pytest.approx(0.0, abs=1e-9)


def test_a_tool_that_never_closes_falls_back_to_its_closest_approach_and_keeps_the_state():
    q = _line_queries()
    start = np.zeros(3)
    steps = np.array([[1.0, 0, 5], [2.0, 0, 3], [6.0, 0, 0.5], [9.0, 0, 4]]) * MM
    pred = _prediction(["psm1"], [start], [steps], [[0.1, 0.2, 0.3, 0.4]])
    ds = _state("single_reveal", "psm1", [5 * MM, 0, 0], q, tools={"psm1": start})
    sel = tool_flow_selection(ds, pred)
    np.testing.assert_allclose(sel.points_obj_m, [[6 * MM, 0, 0]])  # at step 3, 0.5 mm above x = 6 mm
    assert sel.error_mm == pytest.approx(1.0) and sel.detail["tool_flow"]["closing"] == [False]
    # no valid query at all: NaN, as every rule there (the state stays, its error is missing for everyone)
    none = _state("single_reveal", "psm1", [5 * MM, 0, 0], q, tools={"psm1": start}, valid=np.zeros(len(q), bool))
    sel = tool_flow_selection(none, pred)
    assert sel.points_obj_m.shape == (0, 3) and math.isnan(sel.error_mm)


def test_needle_handover_reads_only_the_receiver_and_scores_along_the_arc():
    r = 10 * MM
    ang = np.deg2rad(np.arange(0, 181, 10))  # queries on a half circle of 10 mm, 10 degrees apart
    q = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], axis=1)
    circle = (np.zeros(3), np.array([0.0, 0.0, 1.0]), r)
    truth = q[9]  # 90 degrees
    steps = np.zeros((2, 4, 3))
    steps[0, :] = q[2] - q[0]  # psm1 (the giver) goes to 20 degrees and closes at once
    steps[1, :] = q[12] - q[0]  # psm2 (the receiver) goes to 120 degrees, closes at the last step
    pred = _prediction(["psm1", "psm2"], [q[0], q[0]], steps, [[0.9] * 4, [0.0, 0.0, 0.0, 0.7]])
    ds = _state("needle_handover", "psm2", truth, q, tools={"psm1": q[0], "psm2": q[0]}, circle=circle)
    sel = tool_flow_selection(ds, pred)
    np.testing.assert_allclose(sel.points_obj_m, [q[12]], atol=1e-12)
    assert sel.error_mm == pytest.approx(1000 * r * np.deg2rad(30))  # 30 degrees along the arc, not the chord
    assert sel.detail["tool_flow"] == {"arms": ["psm2"], "steps": [3], "closing": [True],
                                       "jaw_to_truth_mm": pytest.approx(1000 * r * math.sqrt(2))}


def test_bimanual_reveal_proposes_one_point_per_arm_and_scores_the_nearer():
    q = _line_queries(21)
    steps = np.zeros((2, 3, 3))
    steps[0, :, 0] = 15 * MM  # psm1's tool ends over x = 15 mm
    steps[1, :, 0] = 3 * MM  # psm2's over x = 3 mm
    pred = _prediction(["psm1", "psm2"], [[0, 0, 0], [0, 0, 0]], steps, [[0.9] * 3, [0.9] * 3])
    ds = _state("bimanual_reveal", "psm1", [4 * MM, 0, 0], q, tools={"psm1": np.zeros(3), "psm2": np.zeros(3)})
    sel = tool_flow_selection(ds, pred)
    np.testing.assert_allclose(sel.points_obj_m, [[15 * MM, 0, 0], [3 * MM, 0, 0]])  # the grasping arm's first
    assert sel.error_mm == pytest.approx(1.0) and sel.detail["tool_flow"]["arms"] == ["psm1", "psm2"]
    # single-arm tasks read only the grasping arm: psm1's 11 mm error
    one = _state("single_reveal", "psm1", [4 * MM, 0, 0], q, tools={"psm1": np.zeros(3)})
    assert tool_flow_selection(one, pred).error_mm == pytest.approx(11.0)


def test_a_checkpoint_without_the_grasping_arm_or_the_wrong_prediction_is_refused():
    q = _line_queries()
    ds = _state("needle_handover", "psm2", [0, 0, 0], q, tools={"psm1": np.zeros(3), "psm2": np.zeros(3)})
    pred = _prediction(["psm1"], [np.zeros(3)], np.zeros((1, 2, 3)), np.ones((1, 2)))
    with pytest.raises(ConfigError, match=r"arm 'psm2' grasps .* tools are arms \['psm1'\]"):
        tool_flow_selection(ds, pred)
    with pytest.raises(ConfigError, match="reads a Tool Flow prediction"):
        method_grasp_selection("tool_flow", ds, None, seed=0, top_k=5)
    with pytest.raises(ConfigError, match="unknown grasp rule 'toolflow'"):
        method_grasp_selection("toolflow", ds, pred, seed=0, top_k=5)
    with pytest.raises(ConfigError, match=r"grasp_rule = 'toolflow'; use one of .*'tool_flow'"):
        Method(name="x", label="X", grasp_rule="toolflow")


class _StubPredictor:
    """Records its inputs; predicts flow = (query index + 1) mm along x per step and closure 0.2 + 0.1 * sample."""

    horizon = 3

    def __init__(self):
        self.calls = []

    def predict(self, prev, now, q, **kw):
        self.calls.append({"prev": np.asarray(prev), "q": np.asarray(q), **kw})
        b = prev.shape[0] if np.ndim(prev) == 3 else None
        flow = np.zeros((len(q), self.horizon, 3), np.float32)
        flow[:, :, 0] = (np.arange(len(q))[:, None] + 1) * MM
        if b is None:
            return flow, np.full((len(q), self.horizon), 0.2, np.float32)
        closure = np.stack([np.full((len(q), self.horizon), 0.2 + 0.1 * s, np.float32) for s in range(b)])
        return np.repeat(flow[None], b, axis=0), closure


def test_the_generator_is_run_on_the_jaw_midpoints_in_the_checkpoints_tool_order():
    q = _line_queries()
    mids = {"psm1": np.array([1.0, 2.0, 3.0]) * MM, "psm2": np.array([-4.0, 5.0, 6.0]) * MM}
    ds = _state("needle_handover", "psm2", [0, 0, 0], q, tools=mids)
    stub = _StubPredictor()
    from flowkit.deploy.tool_flow_policy import ToolFlowPolicy

    pol = (lambda arms: ToolFlowPolicy(predictor=stub, tools_to_arms=arms, object_kind="needle"))
    pred = predict_tool_flow(pol(["psm2", "psm1"]), ds, samples=3, seed=7, noise_scale=0.5)
    call = stub.calls[0]
    np.testing.assert_allclose(call["q"], np.stack([mids["psm2"], mids["psm1"]]), atol=1e-7)
    assert call["prev"].shape == (3, 4, 3) and call["seed"] == 7 and call["noise_scale"] == 0.5  # 3 samples
    assert call["query_visible"].shape == (3, 2) and call["count_now"] == 4
    np.testing.assert_allclose(pred.closure, 0.3, atol=1e-6)  # the mean of 0.2, 0.3, 0.4
    np.testing.assert_allclose(pred.positions_obj_m("psm1")[-1], mids["psm1"] + [2 * MM, 0, 0], atol=1e-7)
    with pytest.raises(Exception, match=r"no jaw midpoint of arms \['psm3'\]"):
        predict_tool_flow(pol(["psm3"]), ds, samples=1, seed=0)


def test_a_decision_state_leads_the_onset_and_keeps_the_grasped_material_point():
    from flowkit.deploy.config import DeployConfig
    from flowkit.eval.grasp import sim_decision_states

    cfg = DeployConfig(task="needle_pickup", robot="dvrk", policy="oracle", resolution=(160, 120), progress=False)
    (at,), _ = sim_decision_states(cfg, 900000)
    (lead,), _ = sim_decision_states(cfg, 900000, lead_frames=8)
    assert lead.state.frame == at.state.frame - 8
    # At the onset the grasping jaw is on the grasp point (what Tool Flow would be told); 8 frames before, it is not.
    jaw = (lambda s: np.linalg.norm(s.tool_midpoints_obj_m[s.state.arm] - s.state.grasp_point_m))
    assert jaw(at) < 1e-3 and jaw(lead) > 5e-3
    # The needle rests before the grasp: the same material point, where it is at the decision frame.
    assert np.linalg.norm(lead.state.grasp_point_m - at.state.grasp_point_m) < 1e-4
