"""Evaluation seeds are disjoint from the seeds a checkpoint was trained on."""

import json
import shutil

import pytest

from flowkit.errors import InputError
from flowkit.eval.config import EvalSuiteConfig
from flowkit.eval.run import run_suite
from flowkit.eval.seeds import check_disjoint, training_seeds


@pytest.fixture()
def trained_on(tiny_checkpoint, tmp_path):
    """A copy of the tiny checkpoint whose config records a dataset of needle_pickup seeds 5, 6 and single_reveal 7."""
    ds = tmp_path / "ds"
    (ds / "meta" / "flowkit").mkdir(parents=True)
    for i, src in enumerate(["needle_pickup_dvrk_00005", "needle_pickup_dvrk_00006", "single_reveal_lapsurgie_00007"]):
        (ds / "meta" / "flowkit" / f"episode_{i:06d}.json").write_text(json.dumps({"episode_index": i, "source": src}))
    run = tmp_path / "run"
    shutil.copytree(tiny_checkpoint, run)
    cfg = run / "checkpoints" / "step_000001" / "config.yaml"
    cfg.write_text(cfg.read_text() + f"dataset: {ds}\n")
    return run, ds


def test_training_seeds_are_read_through_the_dataset(trained_on):
    run, ds = trained_on
    ts = training_seeds(run)
    assert ts.seeds == {"needle_pickup": {5, 6}, "single_reveal": {7}} and ts.dataset == str(ds) and ts.note == ""
    assert ts.record()["seeds"]["needle_pickup"] == [5, 6, 2]
    check_disjoint("single_reveal", [5, 6], ts)  # another task's scenes: no overlap
    with pytest.raises(InputError, match=r"evaluation seed\(s\) \[6\]; evaluate on unseen seeds, e.g. --seed 7"):
        check_disjoint("needle_pickup", [6, 7, 8], ts)


def test_unknown_training_seeds_say_why(tiny_checkpoint):
    ts = training_seeds(tiny_checkpoint)
    assert ts.seeds == {} and "records no dataset" in ts.note


def test_the_suite_refuses_overlapping_seeds_before_any_rollout(trained_on, tmp_path):
    run, _ = trained_on
    cfg = EvalSuiteConfig(out=tmp_path / "rep", tasks=("needle_pickup",), methods=("surgflow",), trials=2, seed=4,
                          checkpoints=(("surgflow", run),), perception="true")
    with pytest.raises(InputError, match=r"seed\(s\) \[5, 6\]; .* --seed 7"):  # trials and decision states
        run_suite(cfg)
    assert not (tmp_path / "rep" / "rollouts").exists()
