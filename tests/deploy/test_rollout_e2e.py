"""End to end: closed-loop rollouts in the simulator (short, true perception unless said otherwise)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.deploy.config import DeployConfig
from flowkit.deploy.rollout import FAILURE_REASONS, run_rollout


@pytest.mark.parametrize("robot", ["dvrk", "lapsurgie"])
def test_oracle_rollout_picks_up_the_needle(robot):
    r = run_rollout(DeployConfig(task="needle_pickup", robot=robot, policy="oracle", perception="true"), 900000)
    assert r.success, r.detail
    kinds = [e.kind for e in r.events]
    assert kinds.index("close") < kinds.index("grasped")  # the jaws closed on arrival and held the needle
    assert r.replans >= 2 and r.latency_ms["control"] > 0


def test_oracle_rollout_with_online_perception_closes_the_loop():
    """The whole loop: rendered stereo video -> the extraction's stages frame by frame -> oracle contact flow ->
    controller -> dVRK IK; 320x240 is the lowest resolution at which the needle stays resolvable."""
    r = run_rollout(DeployConfig(task="needle_pickup", robot="dvrk", policy="oracle", perception="online",
                                 resolution=(320, 240)), 900000)
    assert r.success, r.detail
    assert r.latency_ms["perception_per_frame"] > 0 and r.num_frames > 20


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from flowkit.testing.checkpoints import write_tiny_checkpoint

    return write_tiny_checkpoint(tmp_path_factory.mktemp("run"))


def test_model_rollout_runs_and_logs_through_the_cli(tiny_checkpoint, tmp_path):
    out = tmp_path / "deploy"
    args = ["deploy", "--robot", "dvrk", "--task", "needle_pickup", "--policy", "model", "--checkpoint",
            str(tiny_checkpoint), "--episodes", "1", "--perception", "true", "--max-duration", "1.5",
            "--controller", "replan_steps=2", "--model-samples", "3", "--out", str(out), "--save", str(tmp_path / "r.rrd")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    recs = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
    assert len(recs) == 1 and recs[0]["policy"] == "model" and recs[0]["replans"] >= 1
    assert recs[0]["success"] or recs[0]["reason"] in FAILURE_REASONS + ("unstable",)
    assert np.isfinite(recs[0]["latency_ms"]["predict"])
    assert (tmp_path / "r.rrd").stat().st_size > 0
    assert "success 0/1" in res.output or "success 1/1" in res.output
    # A rerun of the same command skips the finished rollout.
    res2 = CliRunner().invoke(app, args)
    assert res2.exit_code == 0, res2.output
    assert len((out / "rollouts.jsonl").read_text().splitlines()) == 1


@pytest.mark.parametrize("extra, message", [
    (["--robot", "ur5"], "unknown robot"),
    (["--task", "suturing"], "task"),
    (["--viewpoint", "top"], "viewpoint"),
    (["--policy", "dp4"], "unknown policy"),
    (["--controller", "tau_onn=0.3"], "did you mean 'tau_on'"),
    (["--pipeline", "moving_camera", "--perception", "true"], "needs --perception online"),
    (["--pipeline", "no_such_pipeline"], "no_such_pipeline"),
    (["--set", "masks.impl=sam2"], "stage lift3d (stereo) cannot run online"),  # offline-only masks, before a rollout
    (["--pipeline", "moving_camera", "--set", "egomotion.impl=recorded"], "egomotion (recorded) cannot run online"),
    (["--num-queries", "128"], "sizes the true perception's queries"),  # online perception: the pipeline's K
    (["--perception", "true", "--num-queries", "0"], "give K >= 1 queries"),
])
def test_bad_input_exits_2_with_a_message(extra, message, tmp_path):
    args = ["deploy", "--task", "needle_pickup", "--policy", "oracle", "--out", str(tmp_path / "o")] + extra
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output


def test_controller_overrides_build_a_consistent_config():
    from flowkit.cli.deploy_cmds import build_config

    cfg = build_config(robot="dvrk", task="needle_pickup", checkpoint=None, policy="oracle", episodes=1, seed=0,
                       viewpoint="default", robot_option=[], controller=["tau_on=0.3"], out=None, save=None,
                       workers=1, perception="true", resolution="320x240", max_duration=None, set_=[])
    assert cfg.controller.tau_on == 0.3 and cfg.controller.tau_off == 0.3  # tau_off follows tau_on by default
    assert cfg.pipeline == "default" and cfg.num_queries == 64
    cfg = build_config(robot="dvrk", task="needle_pickup", checkpoint=None, policy="oracle", episodes=1, seed=0,
                       viewpoint="default", robot_option=[], controller=[], out=None, save=None, workers=1,
                       perception="true", resolution="320x240", max_duration=None, set_=[], num_queries=128)
    assert cfg.num_queries == 128  # the oracle's K (a model's K is checked against its dataset's)
    cfg = build_config(robot="dvrk", task="needle_pickup", checkpoint=None, policy="oracle", episodes=1, seed=0,
                       viewpoint="default", robot_option=[], controller=[], out=None, save=None, workers=1,
                       perception="online", resolution="320x240", max_duration=None, set_=[],
                       pipeline="moving_camera")
    assert cfg.pipeline == "moving_camera"  # the online driver runs it (tests/etl/test_online_egomotion.py)


def test_a_dataset_passed_as_checkpoint_exits_2(tmp_path):
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text("{}")
    res = CliRunner().invoke(app, ["deploy", "--task", "needle_pickup", "--checkpoint", str(ds), "--out",
                                   str(tmp_path / "o")])
    assert res.exit_code == 2 and "dataset, not a checkpoint" in res.output
