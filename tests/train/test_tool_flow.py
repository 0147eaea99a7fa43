"""The Tool Flow training table: exact targets on a hand-made dataset of known jaw midpoints, the missing-column
error, and a run that records it is a tool-flow generator (which the SurgFlow side then refuses)."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import tiny_train_config

from flowkit.dataset import keys
from flowkit.errors import ConfigError, InputError
from flowkit.train import DataConfig
from flowkit.train.synthetic import tiny_model_config
from flowkit.train.tool_flow import (
    dataset_tool_names,
    load_tool_frame_table,
    read_generator_kind,
    require_generator_kind,
)
from flowkit.train.trainer import train

FRAMES, N, K_OBJ, H = 5, 64, 2, 2


def mid_of(ep: int, tool: int, t: int) -> np.ndarray:
    """The hand-made jaw midpoint of tool ``tool`` at frame t of episode ``ep`` (m, object frame)."""
    return np.array([0.001 * t + 0.01 * ep, 0.0, 0.0]) if tool == 0 else np.array([0.0, -0.002 * t, 0.005])


CLOSED0 = [0.0, 0.0, 1.0, 1.0, 0.0]  # tool 0 closes at frames 2-3
VALID1 = [1.0, 1.0, 0.0, 1.0, 1.0]  # tool 1 is not located at frame 2


def write_tool_dataset(root: Path, *, tools: int = 2, episodes: int = 2) -> Path:
    """A flowkit contact-flow dataset (N 64 real points, K 2 object queries, H 2) with ``tools`` tools whose jaw
    midpoints, closure and validity are :func:`mid_of`, CLOSED0 and VALID1."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    f32 = (lambda *shape: {"dtype": "float32", "shape": shape, "names": None})
    feats = {keys.POINTCLOUD: f32(N, 3), keys.POINTCLOUD_COUNT: {"dtype": "int64", "shape": (1,), "names": None},
             keys.QUERIES: f32(K_OBJ, 3), keys.QUERY_VISIBILITY: f32(K_OBJ), keys.CONTACT_FLOW: f32(K_OBJ, H, 4),
             keys.CONTACT_FLOW_VALID: f32(K_OBJ, H)}
    for i in range(tools):
        feats.update({keys.jaw_midpoint(i): f32(3), keys.jaw_closed(i): f32(1), keys.jaw_valid(i): f32(1)})
    ds = LeRobotDataset.create(repo_id="flowkit/tools", root=root, fps=10, features=feats, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        for t in range(FRAMES):
            fr = {keys.POINTCLOUD: rng.normal(scale=0.01, size=(N, 3)).astype(np.float32),
                  keys.POINTCLOUD_COUNT: np.array([N]), keys.QUERIES: np.zeros((K_OBJ, 3), np.float32),
                  keys.QUERY_VISIBILITY: np.ones(K_OBJ, np.float32),
                  keys.CONTACT_FLOW: np.zeros((K_OBJ, H, 4), np.float32),
                  keys.CONTACT_FLOW_VALID: np.ones((K_OBJ, H), np.float32), "task": "move the tools"}
            for i in range(tools):
                valid = VALID1[t] if i == 1 else 1.0
                fr[keys.jaw_midpoint(i)] = (mid_of(ep, i, t) * valid).astype(np.float32)  # 0 where not located
                fr[keys.jaw_closed(i)] = np.array([CLOSED0[t] if i == 0 else 0.0], np.float32)
                fr[keys.jaw_valid(i)] = np.array([valid], np.float32)
            ds.add_frame(fr)
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def tool_ds(tmp_path_factory) -> Path:
    return write_tool_dataset(tmp_path_factory.mktemp("tools") / "ds")


def test_targets_are_the_midpoints_displacement_and_closure(tool_ds):
    table = load_tool_frame_table(tool_ds)
    assert table.queries.shape == (2 * FRAMES, 2, 3) and table.target.shape == (2 * FRAMES, 2, H, 4)
    for ep in range(2):
        for t in range(FRAMES):
            r = ep * FRAMES + t
            np.testing.assert_allclose(table.queries[r, 0], mid_of(ep, 0, t), atol=1e-7)
            assert table.visibility[r, 1] == table.known[r, 1] == VALID1[t]
            for h in (1, 2):
                inside = t + h < FRAMES
                ok0 = float(inside)
                assert table.valid[r, 0, h - 1] == ok0, (ep, t, h)
                if inside:  # exact displacement and the closure at t + h
                    np.testing.assert_allclose(table.target[r, 0, h - 1, :3], [0.001 * h, 0, 0], atol=1e-7)
                    assert table.target[r, 0, h - 1, 3] == CLOSED0[t + h]
                ok1 = float(inside and VALID1[t] and VALID1[t + h])
                assert table.valid[r, 1, h - 1] == ok1, (ep, t, h)
                if ok1:
                    np.testing.assert_allclose(table.target[r, 1, h - 1, :3], [0, -0.002 * h, 0], atol=1e-7)
                else:  # never the difference to the 0 written for an unlocated jaw
                    assert not table.target[r, 1, h - 1].any()
    assert table.contact_valid is None and table.horizon == H
    # any H: the midpoints give targets beyond the dataset's contact_flow horizon
    long = load_tool_frame_table(tool_ds, horizon=4)
    assert long.horizon == 4 and long.valid[0, 0].tolist() == [1, 1, 1, 1] and long.valid[1, 0].tolist() == [1, 1, 1, 0]
    np.testing.assert_allclose(long.target[0, 0, 3, :3], [0.004, 0, 0], atol=1e-7)
    assert dataset_tool_names(tool_ds, 2) == ("tool0", "tool1")  # no flowkit episode metadata: generic names


def test_a_dataset_without_tool_columns_is_refused_with_the_fix(tmp_path):
    ds = write_tool_dataset(tmp_path / "no_tools", tools=0, episodes=1)
    with pytest.raises(InputError, match=r"info.json: no tool columns .*jaw_midpoint.*re-export the dataset"):
        load_tool_frame_table(ds)


def test_a_tool_run_records_its_kind_and_each_side_refuses_the_other(tool_ds, tmp_path):
    from flowkit.testing.checkpoints import write_tiny_checkpoint

    cfg = tiny_train_config(tool_ds, tmp_path, model=tiny_model_config(horizon=H), steps=3, eval_every=3,
                            checkpoint_every=3, data=DataConfig(val_fraction=0.5, targets="tool"))
    res = train(cfg)
    assert "ade_mm" in res.val_metrics and not any("grasp" in k for k in res.val_metrics)  # no tool-vs-tool "grasp"
    saved = yaml.safe_load((res.checkpoint / "config.yaml").read_text())
    assert saved["data"]["targets"] == "tool" and saved["data"]["tools"] == ["tool0", "tool1"]
    kind = read_generator_kind(res.run_dir)
    assert (kind.targets, kind.tools, kind.checkpoint) == ("tool", ("tool0", "tool1"), res.checkpoint)
    with pytest.raises(ConfigError, match="a Tool Flow generator .* --policy model needs a SurgFlow"):
        require_generator_kind(res.run_dir, "contact_flow", policy="model")
    from flowkit.train.evaluation import EvalConfig, evaluate_checkpoint

    with pytest.raises(ConfigError, match=r"a Tool Flow generator .*--eval-only scores the object queries"):
        evaluate_checkpoint(EvalConfig(dataset=str(tool_ds), checkpoint=str(res.run_dir)))
    sf = write_tiny_checkpoint(tmp_path / "sf")  # written before data.targets existed: a SurgFlow generator
    assert read_generator_kind(sf).targets == "contact_flow"
    with pytest.raises(ConfigError, match="a SurgFlow contact-flow generator .* needs a Tool Flow generator"):
        require_generator_kind(sf, "tool", policy="tool_flow")


def test_tools_that_disagree_with_the_dataset_or_without_tool_targets_are_refused(tool_ds, tmp_path):
    with pytest.raises(ConfigError, match="DataConfig.tools"):
        DataConfig(tools=("psm1",))  # targets: contact_flow
    cfg = tiny_train_config(tool_ds, tmp_path, model=tiny_model_config(horizon=H),
                            data=DataConfig(targets="tool", tools=("psm1", "psm2")))
    with pytest.raises(ConfigError, match=r"its tools are \['tool0', 'tool1'\], but data.tools"):
        train(cfg)
