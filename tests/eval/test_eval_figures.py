"""The grasp-point strip (its PCA projection, old grasp logs without points) and the rollout recordings of
``flowkit eval --save-rollouts``."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flowkit.cli.main import app
from flowkit.eval.config import EvalSuiteConfig
from flowkit.eval.figures import grasp_strip_figure, pca_plane, project_to_plane, strip_states
from flowkit.eval.grasp import state_points
from flowkit.eval.methods import get_method
from flowkit.eval.report import write_report
from flowkit.eval.run import GRASP_LOG, EvalResult, _grasp

torch.set_num_threads(1)


def _rotation(ax: float, ay: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def _arc_mm(n: int = 40, radius: float = 12.0) -> np.ndarray:
    """A needle-like arc of radius 12 mm, tilted out of every coordinate plane and shifted (object frame, mm)."""
    a = np.linspace(0.2, 2.6, n)
    flat = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], axis=1)
    return flat @ _rotation(0.7, -0.4).T + np.array([3.0, -5.0, 8.0])


def _pairwise(p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p[:, None] - p[None], axis=-1)


def test_projection_keeps_a_tilted_arc_on_its_plane():
    arc = _arc_mm()
    centre, axes = pca_plane(arc)
    assert axes.shape == (2, 3) and axes @ axes.T == pytest.approx(np.eye(2), abs=1e-12)
    xy = project_to_plane(arc, centre, axes)
    # The arc lies in the plane: 2D pairwise distances are the 3D ones (an isometry of the plane).
    assert _pairwise(xy) == pytest.approx(_pairwise(arc), abs=1e-9)
    # The plane's normal is the arc's: (0, 0, 1) rotated.
    normal = _rotation(0.7, -0.4) @ np.array([0.0, 0.0, 1.0])
    assert np.abs(axes @ normal) == pytest.approx([0.0, 0.0], abs=1e-9)
    # A point off the plane projects onto its foot: same 2D position as the point it was lifted from.
    off = arc[5] + 4.0 * normal
    assert project_to_plane(off, centre, axes)[0] == pytest.approx(xy[5], abs=1e-9)
    # The sign convention is deterministic: the same points give the same axes.
    assert pca_plane(arc[::-1])[1] == pytest.approx(axes)


def _state(task, seed, queries_mm, truth_mm, points):
    return {"task": task, "seed": seed, "arm": "psm1", "frame": 10 + seed, "errors_mm": {"surgflow": 1.0, "random": 5.0},
            "queries_obj_mm": np.round(queries_mm, 1).tolist(), "truth_obj_mm": list(truth_mm),
            "points_obj_mm": {m: np.asarray(p).reshape(-1, 3).tolist() for m, p in points.items()}}


def _result(tmp_path, states, methods=("surgflow", "random")):
    cfg = EvalSuiteConfig(out=tmp_path, tasks=("single_reveal", "needle_pickup"), methods=methods, trials=1,
                          decision_seeds=3)
    return EvalResult(config=cfg, methods=list(methods), not_run={}, cells=[], grasp_methods=list(methods),
                      grasp_states=states, grasp_summary=None, grasp_notes=[], training=[])


def _hand_made_states():
    arc = _arc_mm()
    rng = np.random.default_rng(0)
    patch = np.concatenate([rng.uniform(-20, 20, (60, 2)), rng.normal(0, 0.5, (60, 1))], axis=1)
    states = [_state("needle_pickup", s, arc, arc[10 + s], {"surgflow": arc[11 + s], "random": arc[30]})
              for s in range(3)]
    states += [_state("single_reveal", s, patch, patch[0], {"surgflow": patch[1], "random": patch[2:4]})
               for s in range(2)]
    return states


def test_strip_figure_draws_every_state_with_points(tmp_path):
    result = _result(tmp_path, _hand_made_states())
    assert strip_states(result)[1] == 0
    path = grasp_strip_figure(result, tmp_path / "strip.png")
    assert path is not None and path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 5000
    text = Path(write_report(result, tmp_path)).read_text()
    assert "![grasp points against the truth](grasp_strip.png)" in text
    assert (tmp_path / "grasp_strip.png").is_file() and "not drawn in the strip" not in text
    assert "## Rollout recordings" not in text  # save_rollouts = 0: no recordings asked for


def test_old_grasp_log_records_load_and_the_strip_skips_them(tmp_path):
    cfg = EvalSuiteConfig(out=tmp_path, tasks=("needle_pickup",), methods=("random",), trials=1, decision_seeds=1,
                          perception="true", decision_lead_frames=0)
    # A grasp.jsonl written before the log kept points (and before decision states led the onset): the state has
    # only arm, frame and error.
    key = f"needle_pickup|{cfg.seed}|random|random||{cfg.top_k}|{cfg.grasp_samples}"
    old = {"key": key, "task": "needle_pickup", "seed": cfg.seed, "method": "random", "checkpoint": "",
           "states": [{"arm": "psm1", "frame": 42, "error_mm": 7.5}], "note": ""}
    (tmp_path / GRASP_LOG).write_text(json.dumps(old) + "\n")
    said = []
    gm, states, notes = _grasp(cfg, [get_method("random")], {}, said.append)
    assert gm == ["random"] and not said and notes == []  # nothing re-measured
    assert len(states) == 1 and states[0]["errors_mm"] == {"random": 7.5} and "queries_obj_mm" not in states[0]
    assert state_points({"random": old["states"][0]}) == {}

    # Only old states: no strip, and the report says why; old and new together: the new ones are drawn.
    only_old = _result(tmp_path, states, methods=("random",))
    assert grasp_strip_figure(only_old, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    text = Path(write_report(only_old, tmp_path)).read_text()
    assert "1 decision state(s) of `grasp.jsonl` were logged before it kept the grasp points" in text
    assert "grasp_strip.png" not in text
    mixed = _result(tmp_path, states + _hand_made_states()[:1])
    assert strip_states(mixed)[1] == 1
    assert grasp_strip_figure(mixed, tmp_path / "mixed.png").stat().st_size > 0


def test_save_rollouts_records_the_first_trials_and_a_rerun_runs_nothing(tiny_checkpoint, tmp_path):
    out = tmp_path / "rep"
    args = ["eval", "--tasks", "needle_pickup", "--methods", "surgflow", "--trials", "2", "--decision-seeds", "0",
            "--perception", "true", "--max-duration", "1.5", "--controller", "replan_steps=2",
            "--checkpoint", f"surgflow={tiny_checkpoint}", "--save-rollouts", "1", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rrd = out / "rollouts" / "surgflow" / "needle_pickup_default" / "first_trials.rrd"
    assert rrd.is_file() and rrd.stat().st_size > 0 and not list(out.glob("rollouts/**/*.tmp"))
    log = out / "rollouts" / "surgflow" / "needle_pickup_default" / "rollouts.jsonl"
    seeds = [json.loads(x)["seed"] for x in log.read_text().splitlines()]
    assert seeds == [900000, 900001]  # the recorded first trial, then the rest, each once
    text = (out / "report.md").read_text()
    assert "## Rollout recordings" in text and "`rollouts/surgflow/needle_pickup_default/first_trials.rrd`" in text

    # A rerun runs no trial and keeps the recording.
    before = (log.read_text(), rrd.read_bytes())
    res2 = CliRunner().invoke(app, args)
    assert res2.exit_code == 0, res2.output
    assert "seed 9000" not in res2.output and (log.read_text(), rrd.read_bytes()) == before

    # Trials finished but the recording gone: not re-run, the report says the cell was not recorded.
    rrd.unlink()
    res3 = CliRunner().invoke(app, args)
    assert res3.exit_code == 0, res3.output
    assert "seed 9000" not in res3.output and log.read_text() == before[0] and not rrd.exists()
    assert "not recorded: seed(s) [900000] had finished unrecorded" in (out / "report.md").read_text()
