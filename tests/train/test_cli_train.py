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


def test_ctrl_c_prints_a_resume_command_with_options_that_exist(tmp_path, monkeypatch, caplog):
    """The hint used to say --name and --output-dir, which flowkit train does not have."""
    import shlex

    import typer

    from flowkit.train import trainer

    def interrupted(cfg, dist):
        raise KeyboardInterrupt

    monkeypatch.setattr(trainer, "_train", interrupted)
    out = tmp_path / "runs" / "r1"
    res = CliRunner().invoke(app, ["train", str(tmp_path / "ds"), "--out", str(out), "--steps", "7", "--seed", "3"])
    assert res.exit_code == 130, res.output
    hint = res.output.split("resume with:")[1].split()
    assert " ".join(hint) == f"flowkit train {tmp_path / 'ds'} --out {out} --steps 7 --seed 3 --resume"
    options = {o for p in typer.main.get_command(app).commands["train"].params for o in p.opts}
    assert all(w in options for w in hint if w.startswith("--"))
    assert "--name" not in res.output and "--output-dir" not in res.output
    assert "--output-dir" not in caplog.text  # the trainer's own (wrong) hint is filtered out
    assert shlex.split(" ".join(hint))[:2] == ["flowkit", "train"]
