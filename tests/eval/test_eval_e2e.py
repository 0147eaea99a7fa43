"""End to end: a tiny ``flowkit eval`` (oracle and a tiny SurgFlow checkpoint, two trials) writes a complete report,
and a rerun skips every finished trial and decision state."""

import json

import torch
from typer.testing import CliRunner

from flowkit.cli.main import app

torch.set_num_threads(1)


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_tiny_eval_writes_a_complete_report_and_resumes(tiny_checkpoint, tmp_path):
    out = tmp_path / "reports" / "tiny"
    args = ["eval", "--suite", "paper", "--robot", "dvrk", "--tasks", "needle_pickup",
            "--methods", "oracle,surgflow", "--methods", "random,object_flow,surgflow_no_aug", "--trials", "2", "--decision-seeds", "2",
            "--perception", "true", "--resolution", "320x240", "--max-duration", "1.5", "--controller",
            "replan_steps=2", "--checkpoint", f"surgflow={tiny_checkpoint}", "--checkpoint", f"object_flow={tiny_checkpoint}",
            "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "surgflow_no_aug: not run: needs a checkpoint" in res.output and "report:" in res.output

    text = (out / "report.md").read_text()
    assert "## Table I. Task success on the dvrk (default view)" in text
    assert "| Oracle (true contact flow) | " in text and "/2 (" in text
    assert "| SurgFlow w/o aug. | not run |" in text and "not implemented" not in text  # every row registered
    assert "needs a checkpoint" in text and "mask_prob: 0.0" in text  # how to train the missing one
    assert "| Object Flow (w/o contact) | " in text and "| Object Flow (w/o contact) | not run" not in text
    assert "## Table II. Grasp point accuracy on 2 decision states" in text  # needle_pickup: one grasp per seed
    assert "| Random | " in text and "| SurgFlow | " in text and "p_Holm" in text
    assert "Task-success seeds: 900000-900001" in text and "disjointness not checked" in text
    assert "## Against the paper" in text
    for png in ("success.png", "grasp_errors.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"

    trials = _lines(out / "trials.jsonl")
    rollouts = [t for t in trials if t["kind"] == "rollout"]
    assert sorted((t["method"], t["seed"]) for t in rollouts) == [
        (m, s) for m in ("object_flow", "oracle", "surgflow") for s in (900000, 900001)]
    assert all(t["task"] == "needle_pickup" and isinstance(t["success"], bool) for t in rollouts)
    states = [t for t in trials if t["kind"] == "decision_state"]
    assert sorted({t["method"] for t in states}) == ["object_flow", "random", "surgflow"] and len(states) == 6
    assert all(t["error_mm"] is not None and t["error_mm"] >= 0 for t in states)

    # A rerun of the same command skips every finished trial and decision state, and rewrites the same report.
    logs = sorted(out.glob("rollouts/*/*/rollouts.jsonl"))
    before = {p: p.read_text() for p in logs + [out / "grasp.jsonl"]}
    res2 = CliRunner().invoke(app, args)
    assert res2.exit_code == 0, res2.output
    assert "seed 900000" not in res2.output and "grasp accuracy:" not in res2.output
    assert {p: p.read_text() for p in before} == before
    assert _lines(out / "trials.jsonl") == trials


def test_bad_input_exits_2_with_a_message(tmp_path):
    base = ["eval", "--out", str(tmp_path / "r"), "--tasks", "needle_pickup"]
    for extra, message in ((["--methods", "tool_flw"], "unknown method 'tool_flw'"), (["--robot", "ur5"], "unknown robot"),
                           (["--checkpoint", "surgflow"], "give NAME=PATH"),
                           (["--checkpoint", f"surgflow={tmp_path / 'nope'}", "--methods", "surgflow"], "no such folder")):
        res = CliRunner().invoke(app, base + extra)
        assert res.exit_code == 2, res.output
        assert message in res.output
