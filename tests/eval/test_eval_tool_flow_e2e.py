"""End to end: ``flowkit eval`` with a tiny Tool Flow run (trained as tests/train/test_tool_flow.py trains one, on a
synthetic dataset with tool columns) beside a tiny SurgFlow checkpoint gives Tool Flow a Table II row, scored on
the same decision states as SurgFlow and Random and compared with SurgFlow."""

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowkit.cli.main import app

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_tool_flow(tmp_path_factory):
    """A Tool Flow run (``data.targets: tool``, tool ``tool0`` = arm psm1, H 4) of 2 steps on 2 x 6 synthetic frames."""
    from flowkit.train import AugmentConfig, DataConfig, OptimConfig, TrainConfig
    from flowkit.train.synthetic import SyntheticConfig, make_synthetic_dataset, tiny_model_config
    from flowkit.train.trainer import train

    root = tmp_path_factory.mktemp("tool_flow")
    ds = make_synthetic_dataset(root / "ds", SyntheticConfig(episodes=2, frames=6, tools=1))
    cfg = TrainConfig(dataset=str(ds), name="tf", output_dir=str(root / "runs"), model=tiny_model_config(), steps=2,
                      batch_size=4, eval_every=2, checkpoint_every=2, log_every=1, progress=False, num_threads=1,
                      optim=OptimConfig(lr=1e-3, warmup_steps=1), data=DataConfig(val_fraction=0.5, targets="tool"),
                      augment=AugmentConfig(num_patches=8))
    return train(cfg).run_dir


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_tool_flow_gets_a_table_ii_row_on_the_same_decision_states(tiny_checkpoint, tiny_tool_flow, tmp_path):
    out = tmp_path / "report"
    args = ["eval", "--robot", "dvrk", "--tasks", "needle_pickup", "--methods", "surgflow,random,tool_flow",
            "--trials", "1", "--decision-seeds", "2", "--perception", "true", "--resolution", "160x120",
            "--max-duration", "0.5", "--controller", "replan_steps=2", "--checkpoint", f"surgflow={tiny_checkpoint}",
            "--checkpoint", f"tool_flow={tiny_tool_flow}", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output

    states = [t for t in _lines(out / "trials.jsonl") if t["kind"] == "decision_state"]
    by = {m: sorted((t["seed"], t["arm"], t["frame"]) for t in states if t["method"] == m)
          for m in ("surgflow", "random", "tool_flow")}
    assert len(by["tool_flow"]) == 2 and by["tool_flow"] == by["surgflow"] == by["random"]  # paired states
    assert all(t["error_mm"] is not None and t["error_mm"] >= 0 for t in states)

    grasp = {r["method"]: r for r in _lines(out / "grasp.jsonl")}
    assert set(grasp) == {"surgflow", "random", "tool_flow"}
    for s in grasp["tool_flow"]["states"]:
        d = s["tool_flow"]
        assert d["arms"] == ["psm1"] and len(d["steps"]) == len(d["closing"]) == 1 and 0 <= d["steps"][0] < 4
        # its point is one of the state's valid object queries (the candidates of every rule) ...
        assert min(np.linalg.norm(np.subtract(s["queries_obj_mm"], s["points_obj_mm"][0]), axis=1)) < 0.11
        # ... and its query was psm1's jaw midpoint, 16 frames before the onset (--decision-lead-frames): not on it
        assert d["jaw_to_truth_mm"] > 5.0
    errs = [s["error_mm"] for s in grasp["tool_flow"]["states"]]
    assert all(math.isfinite(e) for e in errs)

    text = (out / "report.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Tool Flow |"))
    assert "---" not in row and "n/a" not in row.split("|")[2]  # a median and a paired comparison with SurgFlow
    assert "Table II, SurgFlow vs Tool Flow: measured" in text and "paper Δ 1.3 mm" in text
    assert "Tool Flow: on " in text and " of 2 decision states a tool's predicted closure" in text

    # a rerun measures nothing again
    before = (out / "grasp.jsonl").read_text()
    res2 = CliRunner().invoke(app, args)
    assert res2.exit_code == 0 and "grasp accuracy:" not in res2.output
    assert (out / "grasp.jsonl").read_text() == before
