"""The SurgFlow+IDM action policy closed loop: the generator's flow through the IDM, a rollout through the CLI, and
checkpoints that cannot drive the task refused before any rollout."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.deploy.rollout import FAILURE_REASONS
from flowkit.testing.checkpoints import write_tiny_checkpoint
from flowkit.testing.dp3 import TINY_POINTS, record_tiny_dataset, tiny_idm_config
from flowkit.train.idm import train_idm

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("idm")
    _, ds = record_tiny_dataset(root, episodes=1)
    gen = write_tiny_checkpoint(root / "gen")
    return train_idm(tiny_idm_config(ds, root / "runs", gen, steps=5)).run_dir, gen


def test_act_feeds_the_generators_flow_and_the_live_state_to_the_idm(tiny):
    from flowkit.control.controller import ArmObservation
    from flowkit.deploy.config import DeployConfig
    from flowkit.deploy.idm_policy import IDMPolicy, build_idm_policy
    from flowkit.deploy.policy import Observation, RolloutState

    pol = build_idm_policy(DeployConfig(task="needle_pickup", policy="surgflow_idm", checkpoint=tiny[0]), 3)
    assert isinstance(pol, IDMPolicy) and pol.flow_policy.seed == 3
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.01, 0.01, (TINY_POINTS, 3)).astype(np.float32)
    q = cloud[:8]
    obs = Observation(cloud_prev_obj_m=cloud, cloud_obj_m=cloud, queries_obj_m=q, query_valid=np.ones(8, bool),
                      origin_world_m=np.zeros(3))
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.0, 0.02]
    arms = [ArmObservation(name=n, T_obj_tip=T, jaw_closed=False, jaw_length_m=0.01) for n in ("psm1", "psm2")]
    state = RolloutState(frames_elapsed=0, holding=0, points_world_m=cloud, jaw_angle_rad={"psm1": 0.6, "psm2": 0.6})
    seen = {}
    real = pol.model.actions

    def spy(s, qq, flow, contact, valid):
        seen.update(s=s, flow=flow, contact=contact)
        return real(s, qq, flow, contact, valid)

    pol.model.actions = spy
    chunk = pol.act(obs, state, arms)
    assert seen["flow"].shape == (1, 8, 4, 3) and seen["contact"].shape == (1, 8, 4)  # the generator's Y_t, H 4
    np.testing.assert_allclose(seen["s"][0, :3].numpy(), [0.01, 0.0, 0.02], atol=1e-6)  # the live state
    assert float(seen["s"][0, 7]) == pytest.approx(0.6)
    assert list(chunk.waypoints) == ["psm1"]  # needle_pickup: one active arm
    wps = chunk.waypoints["psm1"]
    assert len(wps) == 4 and all(w.label == "surgflow_idm" for w in wps)  # n_act actions, one frame apart
    assert all(np.allclose(w.T_obj_tip[:3, :3] @ w.T_obj_tip[:3, :3].T, np.eye(3), atol=1e-6) for w in wps)


def test_surgflow_idm_rollout_runs_and_logs_through_the_cli(tiny, tmp_path):
    out = tmp_path / "deploy"
    args = ["deploy", "--robot", "dvrk", "--task", "needle_pickup", "--policy", "surgflow_idm", "--checkpoint",
            str(tiny[0]), "--episodes", "1", "--perception", "true", "--num-points", str(TINY_POINTS),
            "--num-queries", "8", "--resolution", "96x72", "--max-duration", "1.0", "--out", str(out),
            "--save", str(tmp_path / "r.rrd")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    recs = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
    assert len(recs) == 1 and recs[0]["policy"] == "surgflow_idm" and recs[0]["replans"] >= 2, recs
    assert recs[0]["success"] or recs[0]["reason"] in FAILURE_REASONS, recs[0]
    assert recs[0]["reason"] not in ("prediction", "error"), recs[0]["detail"]
    assert np.isfinite(recs[0]["latency_ms"]["predict"]) and (tmp_path / "r.rrd").stat().st_size > 0


def _with_meta(tiny, folder, **changes):
    blob = torch.load(tiny[0] / "idm.pt", weights_only=True)
    blob["meta"].update(changes)
    folder.mkdir()
    torch.save(blob, folder / "idm.pt")
    return folder


def _long_generator(folder):
    from flowkit.model import ContactFlowGenerator, Normalization
    from flowkit.model.checkpoint import LATEST_FILE, write_model_files
    from flowkit.train.synthetic import tiny_model_config

    write_model_files(folder / "checkpoints" / "s1", ContactFlowGenerator(
        tiny_model_config(horizon=8, cloud_tokens=16), Normalization(mean=(0, 0, 0, 0.3), std=(1, 1, 1, 1))))
    (folder / "checkpoints" / LATEST_FILE).write_text("s1\n")
    return folder


@pytest.mark.parametrize("case, message", [
    ("task", "not 'single_reveal'"),
    ("arms", "state size 8 (1 arms"),
    ("no_generator", "which does not exist"),
    ("generator_h", "its generator"),
    ("dataset", "this is a dataset, not a checkpoint"),
])
def test_a_mismatched_checkpoint_exits_2_with_its_reason(tiny, tmp_path, case, message):
    ckpt, task = tiny[0], "needle_pickup"
    if case == "task":
        task = "single_reveal"
    elif case == "arms":
        ckpt = _with_meta(tiny, tmp_path / "one_arm", state_dim=8, n_arms=1)
    elif case == "no_generator":
        ckpt = _with_meta(tiny, tmp_path / "lost", generator=str(tmp_path / "gone"))
    elif case == "generator_h":
        ckpt = _with_meta(tiny, tmp_path / "h8", generator=str(_long_generator(tmp_path / "gen8")))
    elif case == "dataset":
        ckpt = tmp_path / "ds"
        (ckpt / "meta").mkdir(parents=True)
        (ckpt / "meta" / "info.json").write_text("{}")
    args = ["deploy", "--task", task, "--policy", "surgflow_idm", "--checkpoint", str(ckpt), "--perception",
            "true", "--num-points", str(TINY_POINTS), "--episodes", "1", "--out", str(tmp_path / "o")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.output.split()), res.output
    assert not (tmp_path / "o" / "rollouts.jsonl").exists()  # refused before any rollout


def test_eval_runs_surgflow_idm_and_reads_its_training_seeds(tiny):
    from flowkit.eval.methods import PLANNED_METHODS, get_method
    from flowkit.eval.seeds import training_seeds

    m = get_method("surgflow_idm")
    assert m.policy == "surgflow_idm" and m.label == "SurgFlow+IDM" and "surgflow_idm" not in PLANNED_METHODS
    assert m.checkpoint_path({"surgflow_idm": tiny[0]}) == tiny[0]
    ts = training_seeds(tiny[0])  # the IDM run's idm.yaml records its dataset, whose recordings name their seeds
    assert ts.seeds == {"needle_pickup": {0}} and ts.note == "", ts.record()
