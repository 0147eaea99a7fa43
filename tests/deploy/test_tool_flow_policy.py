"""The Tool Flow action policy: the jaw midpoint of a live arm, the grasp point and jaw rules on hand-made
predictions, the decoded rigid motion, the refusal of checkpoints whose tools disagree with the task's arms, and a
short rollout through the CLI on a tool-flow generator trained for a few steps."""

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.control.controller import ArmObservation
from flowkit.deploy.rollout import FAILURE_REASONS
from flowkit.deploy.tool_flow_policy import (
    ToolFlowPolicy,
    check_tool_flow_checkpoint,
    jaw_command,
    jaw_midpoint_obj_m,
    tool_arms,
)
from flowkit.errors import ConfigError
from flowkit.train.metrics import tool_flow_grasp_point


def test_the_jaw_midpoint_is_the_datasets():
    from flowkit.robots import get_robot

    arm = get_robot("dvrk").arm("psm1")
    for jaw in (0.0, 0.6):
        arm.set_jaw(jaw)
        assert arm.jaw_angle_rad == pytest.approx(jaw)
        origin = np.array([0.01, -0.02, 0.03])
        T = np.array(arm.tip_pose(), float)
        T[:3, 3] -= origin
        got = jaw_midpoint_obj_m(T, arm.features.jaw_length_m, arm.jaw_angle_rad)
        np.testing.assert_allclose(got, arm.jaw_midpoint_world() - origin, atol=1e-12)


def test_the_grasp_point_is_the_cloud_point_nearest_the_predicted_closing_position():
    pos = np.array([[0.0, 0, 0.02], [0.0, 0, 0.01], [0.0, 0, 0.004], [0.0, 0, 0.0]])  # (H, 3) descending
    cloud = np.array([[0.003, 0, 0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.011], [np.nan, 0, 0]])
    j, point = tool_flow_grasp_point(pos, np.array([0.1, 0.4, 0.7, 0.9]), cloud)
    assert j == 2 and point.tolist() == [0.0, 0.0, 0.0]  # step 2 (closure 0.7 > 0.5) at z 4 mm: the origin
    j, point = tool_flow_grasp_point(pos, np.array([0.1, 0.6, 0.7, 0.9]), cloud)
    assert j == 1 and point.tolist() == [0.0, 0.0, 0.011]
    assert tool_flow_grasp_point(pos, np.full(4, 0.5), cloud) is None  # never above 0.5: no grasp


def test_a_free_jaw_closes_within_the_threshold_and_not_beyond():
    gp = np.zeros(3)
    mids = np.array([[0.01, 0, 0], [0.0031, 0, 0], [0.0029, 0, 0], [0.0, 0, 0]])
    c = np.ones(4)
    assert jaw_command(False, mids, c, gp, current_m=np.array([0.02, 0, 0])) == ("close", 2)
    assert jaw_command(False, mids[:2], c[:2], gp, current_m=np.array([0.02, 0, 0])) == (None, -1)  # 3.1 mm: no
    assert jaw_command(False, mids, c, gp, current_m=np.array([0.0, 0.0025, 0])) == ("close", -1)  # already there
    assert jaw_command(False, mids, c, gp, close_distance_m=0.0005) == ("close", 3)
    assert jaw_command(False, mids, c, None) == (None, -1)  # no closing predicted: no grasp point
    # a closed jaw opens where the predicted closure falls below 0.5, and never closes again in the chunk
    assert jaw_command(True, mids, np.array([0.9, 0.6, 0.4, 0.2]), gp) == ("open", 2)
    assert jaw_command(True, mids, np.array([0.9, 0.6, 0.5, 0.7]), gp) == (None, -1)


class _Horizon:
    horizon = 4


def _arm(name: str, mid=(0.0, 0.0, 0.025), closed: bool = False, tilt_deg: float = 0.0) -> ArmObservation:
    """An arm whose (closed) jaw midpoint is at ``mid``; jaw length 1 cm."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    # approach axis z pointing down toward the object, tilted about x by tilt_deg
    T[:3, :3] = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(mid) - 0.005 * T[:3, 2]
    return ArmObservation(name=name, T_obj_tip=T, jaw_closed=closed, jaw_length_m=0.01)


def test_the_chunk_translates_the_jaw_midpoint_and_closes_on_arrival():
    pol = ToolFlowPolicy(predictor=_Horizon(), tools_to_arms=["psm1", "psm2"], object_kind="tissue", n_active=1)
    arms = [_arm("psm1", tilt_deg=30.0), _arm("psm2", mid=(0.05, 0, 0.025))]
    q = np.stack([jaw_midpoint_obj_m(a.T_obj_tip, a.jaw_length_m, 0.0) for a in arms])  # psm1's at z 25 mm
    flow = np.zeros((2, 4, 3))
    flow[0, :, 2] = [-0.01, -0.02, -0.024, -0.025]  # down onto the cloud at z 0
    flow[0, :, 0] = 0.001 * np.arange(1, 5)
    closure = np.array([[0.1, 0.2, 0.8, 0.9], [0.0] * 4])
    gx, gy = np.meshgrid(np.linspace(-0.02, 0.02, 9), np.linspace(-0.02, 0.02, 9))
    cloud = np.stack([gx.ravel(), gy.ravel(), np.zeros(81)], axis=1)  # a flat sheet, normal +z
    chunk = pol.chunk_of(q, flow, closure, cloud, arms, {"psm1": 0.0, "psm2": 0.0})
    assert list(chunk.waypoints) == ["psm1"]  # only the task's active arm is commanded
    wps = chunk.waypoints["psm1"]
    # step 3 (index 2) brings the midpoint to z 1 mm, within 3 mm of the grasp point: arrive there, dwell, close
    assert [w.jaw for w in wps] == [None, None, None, "close"] and chunk.decisions["psm1"].action == "approach"
    mids = [jaw_midpoint_obj_m(w.T_obj_tip, 0.01, 0.0) for w in wps[:3]]
    np.testing.assert_allclose(mids, q[0] + flow[0, :3], atol=1e-12)  # the translation is the predicted flow
    np.testing.assert_allclose(chunk.decisions["psm1"].grasp_point_m, [0.005, 0.0, 0.0])  # nearest (3 mm, 0, 0)
    assert chunk.decisions["psm1"].onset_step == 2 and all(w.duration_s == pytest.approx(1 / 15) for w in wps[:3])
    # the approach axis turns from 30 deg off to opposite the sheet's normal at the closing step (no shaft given:
    # no tilt toward it), a third of the way per step
    z = np.array([w.T_obj_tip[:3, 2] for w in wps])
    np.testing.assert_allclose(np.degrees(np.arccos(-z[:3, 2])), [20.0, 10.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(wps[3].T_obj_tip, wps[2].T_obj_tip)  # the dwell closes where it arrived
    # closed now: the next chunk keeps the orientation and opens where the closure falls
    closure2 = np.array([[0.9, 0.3, 0.1, 0.0], [0.0] * 4])
    arms2 = [ArmObservation(name="psm1", T_obj_tip=wps[-1].T_obj_tip, jaw_closed=True, jaw_length_m=0.01), arms[1]]
    q2 = np.stack([jaw_midpoint_obj_m(a.T_obj_tip, 0.01, 0.0) for a in arms2])
    flow2 = np.zeros((2, 4, 3))
    flow2[0, :, 2] = 0.002 * np.arange(1, 5)  # lifting
    chunk2 = pol.chunk_of(q2, flow2, closure2, cloud, arms2, {})
    w2 = chunk2.waypoints["psm1"]
    assert [w.jaw for w in w2] == [None, "open", None, None] and chunk2.decisions["psm1"].action == "release"
    for w in w2:
        np.testing.assert_allclose(w.T_obj_tip[:3, :3], arms2[0].T_obj_tip[:3, :3], atol=1e-12)


def test_tools_that_disagree_with_the_tasks_arms_are_refused():
    assert tool_arms(["psm2", "psm1"], ["psm1", "psm2"], 2, "ck") == ["psm2", "psm1"]  # by name
    assert tool_arms(["tool0", "tool1"], ["right", "left"], 2, "ck") == ["right", "left"]  # else in order
    assert tool_arms(["psm1"], ["psm1", "psm2"], 1, "ck") == ["psm1"]
    with pytest.raises(ConfigError, match=r"K = 3 tools .* the robot has 2 arms"):
        tool_arms(["a", "b", "c"], ["psm1", "psm2"], 1, "ck")
    with pytest.raises(ConfigError, match=r"do not include the task's active arm\(s\) \['psm2'\]"):
        tool_arms(["psm1"], ["psm1", "psm2"], 2, "ck")
    with pytest.raises(ConfigError, match=r"active arm\(s\) \['psm1'\]"):
        tool_arms(["psm2"], ["psm1", "psm2"], 1, "ck")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A one-episode needle_pickup true-label dataset (tools psm1, psm2) and a Tool Flow run of 2 steps on it."""
    from flowkit.testing.dp3 import record_tiny_dataset

    root = tmp_path_factory.mktemp("tool_flow")
    _, ds = record_tiny_dataset(root, episodes=1)
    run = root / "runs" / "tf"
    res = CliRunner().invoke(app, ["train", str(ds), "--config", "tool_flow_cpu", "--out", str(run), "--steps", "2",
                                   "--device", "cpu"])
    assert res.exit_code == 0, res.output
    return ds, run


def test_tool_flow_rollout_runs_and_logs_through_the_cli(tiny, tmp_path):
    out = tmp_path / "deploy"
    args = ["deploy", "--robot", "dvrk", "--task", "needle_pickup", "--policy", "tool_flow", "--checkpoint",
            str(tiny[1]), "--episodes", "1", "--perception", "true", "--num-points", "64", "--resolution", "96x72",
            "--max-duration", "1.0", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    recs = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
    assert len(recs) == 1 and recs[0]["policy"] == "tool_flow" and recs[0]["replans"] >= 2, recs
    assert recs[0]["success"] or recs[0]["reason"] in FAILURE_REASONS, recs[0]
    assert recs[0]["reason"] not in ("prediction", "error"), recs[0]["detail"]
    assert np.isfinite(recs[0]["latency_ms"]["predict"])


def test_checkpoints_of_the_other_kind_or_other_tools_are_refused(tiny, tmp_path):
    import shutil

    from flowkit.deploy.config import DeployConfig
    from flowkit.testing.checkpoints import write_tiny_checkpoint

    _, run = tiny
    base = {"task": "needle_pickup", "perception": "true", "num_points": 64, "num_queries": 8}
    assert check_tool_flow_checkpoint(DeployConfig(policy="tool_flow", checkpoint=run, **base)) == ["psm1", "psm2"]
    sf = write_tiny_checkpoint(tmp_path / "sf")
    with pytest.raises(ConfigError, match="a SurgFlow contact-flow generator"):
        check_tool_flow_checkpoint(DeployConfig(policy="tool_flow", checkpoint=sf, **base))
    three = tmp_path / "three"
    shutil.copytree(run, three)
    for f in three.glob("checkpoints/*/config.yaml"):  # the same run, as if trained on three tools
        cfg = yaml.safe_load(f.read_text())
        cfg["data"]["tools"] = ["psm1", "psm2", "psm3"]
        f.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ConfigError, match="K = 3 tools"):
        check_tool_flow_checkpoint(DeployConfig(policy="tool_flow", checkpoint=three, **base))
    # and the SurgFlow deploy refuses the tool-flow run (exit 2, the fix named)
    args = ["deploy", "--task", "needle_pickup", "--policy", "model", "--checkpoint", str(run), "--perception",
            "true", "--num-points", "64", "--num-queries", "8", "--episodes", "1", "--out", str(tmp_path / "o")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "a Tool Flow generator" in " ".join(res.output.split()) and "--policy tool_flow" in res.output
