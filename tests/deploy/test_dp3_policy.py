"""The DP3 action policy closed loop: the live state matches the dataset's, a rollout runs through the CLI, and a
checkpoint that cannot drive the task is refused."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.deploy.dp3_policy import DP3Policy, live_state
from flowkit.deploy.rollout import FAILURE_REASONS, _arm_observation
from flowkit.testing.dp3 import TINY_POINTS, record_tiny_dataset, tiny_dp3_config
from flowkit.train.dp3 import load_dp3_checkpoint, load_dp3_table, train_dp3

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("dp3")
    rec, ds = record_tiny_dataset(root, episodes=1)
    run = train_dp3(tiny_dp3_config(ds, root / "runs", steps=5)).run_dir
    return rec, ds, run


def test_state_from_the_live_arm_equals_the_dataset_state(tiny):
    from flowkit.robots import get_robot

    rec, ds, _ = tiny
    folder = next(p for p in sorted(rec.iterdir()) if p.is_dir())
    gt = folder / "gt"
    joints = np.load(gt / "robot_joints.npy")  # (T, A, dof) jaw last
    tracks, vis = np.load(gt / "tracks_world_m.npy").astype(np.float64), np.load(gt / "track_visible.npy")
    origin = tracks[0, vis[0]].mean(axis=0)  # the dataset's object frame
    table = load_dp3_table(ds)
    robot = get_robot("dvrk")
    names = robot.arm_names
    prev = None
    for t in range(len(joints)):  # every frame, in order: quaternion signs are kept continuous like the dataset's
        arms = []
        for a, n in enumerate(names):
            arm = robot.arm(n)
            arm.set_joint_positions(joints[t, a])
            arms.append(_arm_observation(arm, origin))
        s = live_state(arms, [robot.arm(n).jaw_angle_rad for n in names], prev)
        prev = s.reshape(-1, 8)[:, 3:7].astype(np.float64)
        np.testing.assert_allclose(s, table.state[t], atol=2e-5)
    assert not np.allclose(table.state[0], table.state[-1])  # the arm moved: the check compared moving poses


def test_the_chunk_commands_poses_one_frame_apart_and_the_jaw_on_its_threshold(tiny):
    from flowkit.control.controller import ArmObservation

    ck = load_dp3_checkpoint(tiny[2])
    ck.meta = {**ck.meta, "jaw_closed_below_rad": [0.5, None]}
    pol = DP3Policy(ck, n_active=1)
    arms = [ArmObservation(name=n, T_obj_tip=np.eye(4), jaw_closed=False, jaw_length_m=0.01) for n in ("a", "b")]
    acts = np.zeros((3, 16))
    acts[:, 6] = acts[:, 14] = 1.0  # qw
    acts[:, 0] = [0.001, 0.002, 0.003]
    acts[:, 7] = [1.0, 0.2, 0.1]  # closes at the second action
    chunk = pol.chunk_of(acts, arms)
    assert list(chunk.waypoints) == ["a"]  # only the task's active arm is commanded
    wps = chunk.waypoints["a"]
    assert [w.jaw for w in wps] == [None, "close", None] and chunk.decisions["a"].action == "approach"
    np.testing.assert_allclose([w.T_obj_tip[0, 3] for w in wps], [0.001, 0.002, 0.003])
    assert all(w.duration_s == pytest.approx(1 / 15) for w in wps)


def test_dp3_rollout_runs_and_logs_through_the_cli(tiny, tmp_path):
    out = tmp_path / "deploy"
    args = ["deploy", "--robot", "dvrk", "--task", "needle_pickup", "--policy", "dp3", "--checkpoint", str(tiny[2]),
            "--episodes", "1", "--perception", "true", "--num-points", str(TINY_POINTS), "--resolution", "96x72",
            "--max-duration", "1.0", "--out", str(out), "--save", str(tmp_path / "r.rrd")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    recs = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
    assert len(recs) == 1 and recs[0]["policy"] == "dp3" and recs[0]["replans"] >= 2, recs
    assert recs[0]["success"] or recs[0]["reason"] in FAILURE_REASONS, recs[0]
    assert recs[0]["reason"] not in ("prediction", "error"), recs[0]["detail"]
    assert np.isfinite(recs[0]["latency_ms"]["predict"]) and (tmp_path / "r.rrd").stat().st_size > 0


@pytest.mark.parametrize("extra, message", [
    (["--num-points", "1024"], "trained on clouds of N = 64 points, but deploy perceives 1024"),
    (["--task", "single_reveal", "--num-points", "64"], "not 'single_reveal'"),
])
def test_a_mismatched_checkpoint_exits_2_with_its_reason(tiny, tmp_path, extra, message):
    args = ["deploy", "--task", "needle_pickup", "--policy", "dp3", "--checkpoint", str(tiny[2]), "--perception",
            "true", "--episodes", "1", "--out", str(tmp_path / "o"), *extra]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.output.split()), res.output


def test_a_state_size_other_than_the_robots_is_refused(tiny, tmp_path):
    import torch as _t

    from flowkit.deploy.config import DeployConfig
    from flowkit.deploy.dp3_policy import check_dp3_checkpoint
    from flowkit.errors import InputError

    blob = _t.load(tiny[2] / "dp3.pt", weights_only=True)
    blob["meta"]["state_dim"], blob["meta"]["n_arms"] = 8, 1
    (tmp_path / "one_arm").mkdir()
    _t.save(blob, tmp_path / "one_arm" / "dp3.pt")
    cfg = DeployConfig(task="needle_pickup", policy="dp3", checkpoint=tmp_path / "one_arm", perception="true",
                       num_points=TINY_POINTS)
    with pytest.raises(InputError, match="state size 8 .* has 2 arms"):
        check_dp3_checkpoint(cfg)
