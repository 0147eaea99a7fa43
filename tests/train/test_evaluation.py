"""Held-out evaluation (``flowkit train --eval-only``): decision states from a recording's gt/, grasp errors
with known answers, and one end-to-end run on a tiny synthetic dataset with hand-written gt/ folders."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_train_config
from typer.testing import CliRunner

from flowkit.dataset import keys
from flowkit.dataset.meta import episode_meta_path, write_json_atomic
from flowkit.train.data import load_frame_table, split_episodes
from flowkit.train.evaluation import (
    DecisionState,
    EvalConfig,
    decision_states,
    evaluate_checkpoint,
    grasp_errors,
    grasp_onsets,
    validation_rows,
)
from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset, synthetic_episode
from flowkit.train.trainer import train

ORIGIN = np.array([0.1, -0.2, 0.05])  # object-frame origin in the (fake) world
SYN = SyntheticConfig(episodes=4, frames=12, occlusion_prob=0.0, lost_prob=0.0, seed=5)


def _write_recording(recordings: Path, ds: Path, e: int) -> np.ndarray:
    """A gt/ folder for synthetic episode ``e`` (one arm, tool0): contact while the jaw is closed on the
    query nearest the jaw, the grasp point = the jaw midpoint at the first closed frame. Returns that
    grasp point in the object frame."""
    frames = synthetic_episode(SYN, e)
    jaw = np.stack([f[keys.jaw_midpoint(0)] for f in frames]).astype(np.float64)
    closed = np.array([f[keys.jaw_closed(0)][0] > 0 for f in frames])
    q = np.stack([f[keys.QUERIES] for f in frames]).astype(np.float64)
    contact = np.zeros((len(frames), q.shape[1], 1), bool)
    for t in np.flatnonzero(closed):
        contact[t, np.linalg.norm(q[t] - jaw[t], axis=1).argmin(), 0] = True
    t_on = int(np.flatnonzero(closed)[0])
    name = f"synth_dvrk_{e:05d}"
    rec = recordings / "synth" / name
    (rec / "gt").mkdir(parents=True)
    (rec / "meta.json").write_text(json.dumps({"task_name": "synth", "arms": ["psm1"]}))
    (rec / "gt" / "outcome.json").write_text(json.dumps({"grasp_point_world_m": {"psm1": (jaw[t_on] + ORIGIN).tolist()}}))
    np.save(rec / "gt" / "contact.npy", contact)
    np.save(rec / "gt" / "tracks_world_m.npy", (q + ORIGIN).astype(np.float32))
    write_json_atomic(episode_meta_path(ds, e), {"episode_index": e, "source": name, "task": "grasp and move",
                                                "origin_world_m": ORIGIN.tolist()})
    return jaw[t_on]


@pytest.fixture(scope="module")
def evaluated_run(tmp_path_factory):
    """(dataset, recordings, run folder, {episode: true grasp point (object frame)}) after 2 training steps."""
    root = tmp_path_factory.mktemp("eval")
    ds = make_synthetic_dataset(root / "ds", SYN)
    recordings = root / "videos"
    truth = {e: _write_recording(recordings, ds, e) for e in range(SYN.episodes)}
    cfg = tiny_train_config(ds, root / "runs", steps=2, eval_every=2, checkpoint_every=2)
    res = train(cfg)
    return ds, recordings, res.run_dir, truth, cfg


def test_grasp_onsets_first_grasp_per_arm_and_receiver_only_for_handover():
    contact = np.zeros((10, 4, 2), bool)
    contact[3:6, 0, 0] = True  # arm a grasps at 3, releases, grasps again at 8
    contact[8:, 0, 0] = True
    contact[5:, 2, 1] = True  # arm b grasps at 5
    assert grasp_onsets(contact, ["a", "b"], "bimanual_reveal") == [("a", 3), ("b", 5)]
    assert grasp_onsets(contact, ["a", "b"], "needle_handover") == [("b", 5)]
    assert grasp_onsets(np.zeros((4, 2, 1), bool), ["a"], "needle_pickup") == []


def test_grasp_errors_needle_arc_and_tissue_known_answer():
    # 12 queries on a horizontal circle (radius 12 mm) every 10 deg from 0; the true grasp point at 30 deg.
    r = 0.012
    ang = np.radians(np.arange(12) * 10.0)
    q = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(12)], 1)
    contact = np.zeros((12, 2))
    contact[8, 1] = 0.9  # SurgFlow picks 80 deg: 50 deg along the arc from the truth
    flow = np.zeros((12, 2, 3))
    flow[3, -1, 2] = 0.01  # largest motion at 30 deg ...
    flow[4, -1, 2] = flow[2, -1, 2] = 0.009  # ... and its neighbours: Max Flow's mean of top-k
    truth = q[3]
    circle = (np.zeros(3), np.array([0.0, 0.0, 1.0]), r)
    s = DecisionState(episode=0, row=0, frame=0, arm="psm2", task="needle_handover", grasp_point_m=truth,
                      needle_circle=circle)
    e = grasp_errors(s, q, flow, contact, seed=0, top_k=1)
    assert e["surgflow"] == pytest.approx(1000 * r * np.radians(50), rel=1e-9)
    assert e["max_flow"] == pytest.approx(0.0, abs=1e-9)
    tissue = DecisionState(episode=0, row=0, frame=0, arm="psm1", task="single_reveal", grasp_point_m=truth)
    et = grasp_errors(tissue, q, flow, contact, seed=0, top_k=1)
    assert et["surgflow"] == pytest.approx(1000 * np.linalg.norm(q[8] - truth))  # the chord
    assert et["surgflow"] < e["surgflow"]
    assert grasp_errors(tissue, q, flow, contact, seed=0)["random"] == et["random"]  # seeded


def test_validation_rows_per_task_seeded():
    rows = np.arange(100)
    tasks = np.array(["a"] * 70 + ["b"] * 30)
    r = validation_rows(rows, tasks, per_task=40, seed=1)
    assert len(r) == 70 and (tasks[r] == "a").sum() == 40 and (tasks[r] == "b").sum() == 30
    np.testing.assert_array_equal(r, validation_rows(rows, tasks, per_task=40, seed=1))
    assert not np.array_equal(r, validation_rows(rows, tasks, per_task=40, seed=2))


def test_decision_states_read_from_the_recordings(evaluated_run):
    ds, recordings, _, truth, cfg = evaluated_run
    table = load_frame_table(ds)
    split = split_episodes(table, cfg.data.val_fraction, cfg.seed, min_cloud_points=cfg.data.min_cloud_points)
    states, notes = decision_states(table, split.val_episodes, recordings)
    assert notes == [] and [s.episode for s in states] == list(split.val_episodes)
    for s in states:
        assert s.frame == SYN.frames // 4  # the synthetic tool closes at T // 4
        assert table.episode[s.row] == s.episode
        np.testing.assert_allclose(s.grasp_point_m, truth[s.episode], atol=1e-6)  # world -> object frame
    # a missing recording is a note, not a crash
    _, notes = decision_states(table, split.val_episodes, recordings / "nowhere")
    assert len(notes) == len(split.val_episodes) and "not found" in notes[0]


def test_evaluate_checkpoint_end_to_end(evaluated_run):
    ds, recordings, run_dir, _, _ = evaluated_run
    ec = EvalConfig(dataset=str(ds), checkpoint=str(run_dir), recordings=str(recordings), val_samples=8,
                    samples=3, device="cpu")
    rep = evaluate_checkpoint(ec)
    assert sum(rep.rows_per_task.values()) == 8  # one task, 12 held-out frames, 8 drawn
    f = rep.flow
    assert f["min_ade_mm"] <= f["mean_sample_ade_mm"] + 1e-9
    assert sum(f[f"{s}_share"] for s in ("moving", "static_then_moving", "static")) == pytest.approx(1.0)
    assert f["zero_ade_mm"] > 0 and math.isfinite(f["cv_ade_mm"])
    assert rep.grasp is not None and rep.grasp["n"]["all"] == len(rep.decision_states) >= 1
    assert set(rep.decision_states[0]) >= {"surgflow_error_mm", "random_error_mm", "max_flow_error_mm"}
    again = evaluate_checkpoint(ec)  # seeded: the same rows, noise and picks
    assert again.flow == f and again.decision_states == rep.decision_states


def test_cli_eval_only_prints_tables_and_writes_json(evaluated_run, tmp_path):
    from flowkit.cli.main import app

    ds, recordings, run_dir, _, _ = evaluated_run
    out = tmp_path / "report.json"
    res = CliRunner().invoke(app, ["train", str(ds), "--eval-only", "--checkpoint", str(run_dir), "--recordings",
                                   str(recordings), "--val-samples", "6", "--k", "2", "--device", "cpu",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "minADE@2" in res.output and "const. velocity" in res.output and "max_flow" in res.output
    data = json.loads(out.read_text())
    assert data["samples"] == 2 and "moving_min_ade_mm" in data["flow"] and data["grasp"]["n"]["all"] >= 1
    # without reachable gt/ the grasp-point part is skipped with a message, the rest still runs
    res = CliRunner().invoke(app, ["train", str(ds), "--eval-only", "--checkpoint", str(run_dir), "--val-samples",
                                   "4", "--k", "1", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert "grasp-point error skipped" in res.output and "--recordings" in res.output and "minADE@1" in res.output
    res = CliRunner().invoke(app, ["train", str(ds), "--eval-only"])
    assert res.exit_code != 0 and "--checkpoint" in res.output


def test_training_validation_logs_split_figures_next_to_the_old_columns(evaluated_run):
    import csv

    _, _, run_dir, _, _ = evaluated_run
    with (run_dir / "metrics.csv").open() as f:
        row = [r for r in csv.DictReader(f) if r["val_loss"]][-1]
    assert float(row["ade_mm"]) > 0 and float(row["zero_ade_mm"]) > 0 and row["random_grasp_error_mm"] != ""
    assert float(row["min_ade_mm"]) <= float(row["mean_sample_ade_mm"]) + 1e-9
    shares = [float(row[f"{s}_share"]) for s in ("moving", "static_then_moving", "static")]
    assert sum(shares) == pytest.approx(1.0) and shares[0] > 0  # the synthetic object is carried
    assert float(row["moving_cv_ade_mm"]) < float(row["moving_zero_ade_mm"])  # constant speed: CV wins
