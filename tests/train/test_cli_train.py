"""``flowkit train``: one fast end-to-end run through the CLI."""

import csv

from conftest import tiny_train_config
from typer.testing import CliRunner

from flowkit.cli.main import app


def test_cli_train_writes_run_and_reports_metrics_against_baselines(synth_ds, tmp_path):
    cfg_yaml = tmp_path / "tiny.yaml"
    cfg_yaml.write_text(tiny_train_config(synth_ds, tmp_path, eval_every=4, checkpoint_every=4).to_yaml())
    out = tmp_path / "runs" / "cli"
    res = CliRunner().invoke(
        app, ["train", str(synth_ds), "--out", str(out), "--config", str(cfg_yaml), "--steps", "4", "--device", "cpu"]
    )
    assert res.exit_code == 0, res.output
    assert "zero motion" in res.output and "random query" in res.output and "step 4" in res.output
    assert (out / "checkpoints" / "latest").read_text().strip() == "step_000004"
    with (out / "metrics.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    assert int(last["step"]) == 4 and float(last["ade_mm"]) > 0 and float(last["zero_ade_mm"]) > 0
