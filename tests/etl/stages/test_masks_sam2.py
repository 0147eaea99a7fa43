"""masks: sam2 through the published ``sam2`` package with a tiny randomly initialised checkpoint built here:
config, loading, prompting, propagation, output conversion, refusals and the cache key (issue 14 §4)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from flowkit.errors import ConfigError, PluginUnavailableError
from flowkit.etl.prompts import ObjectPrompt, Prompts, ToolPrompt

from .synth import H, W, default_prompts, make_ctx, scene

sam2 = pytest.importorskip("sam2", reason="sam2 is installed by `make install`")
torch = pytest.importorskip("torch")

from flowkit.etl.stages.masks_sam2 import (  # noqa: E402
    MasksSam2,
    MasksSam2Config,
    masks_from_logits,
    resolve_model_cfg,
)
from flowkit.testing.sam2_tiny import write_tiny_sam2  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    return write_tiny_sam2(tmp_path_factory.mktemp("sam2"))


def _frames(T: int) -> list[dict]:
    return [{"left": scene(t)[0], "right": scene(t)[0]} for t in range(T)]


def _stage(tiny, **kw) -> MasksSam2:
    cfg_file, ckpt = tiny
    return MasksSam2(MasksSam2Config(checkpoint=str(ckpt), model_cfg=str(cfg_file), device="cpu", **kw))


def test_the_tiny_model_runs_end_to_end_with_flowkits_outputs(tiny):
    T = 3
    stage = _stage(tiny)
    ctx = make_ctx(T, prompts=default_prompts())
    out = list(stage.process_frames(ctx, {}, iter(_frames(T))))
    meta = stage.finalize(ctx)[1].meta
    assert len(out) == T
    for o in out:
        assert o["object_mask"].dtype == np.uint8 and o["object_mask"].shape == (H, W)
        assert set(np.unique(o["object_mask"])) <= {0, 1}
        assert o["tool_mask"].dtype == np.uint8 and o["tool_mask"].shape == (H, W)
        assert set(np.unique(o["tool_mask"])) <= {0, 1}  # one tool: bit 0 only
        assert not np.any((o["object_mask"] > 0) & (o["tool_mask"] > 0))  # a tool pixel is not object
        u0, v0, u1, v1 = o["roi"].tolist()
        assert o["roi"].dtype == np.int32 and 0 <= u0 < u1 <= W and 0 <= v0 < v1 <= H
    assert out[0]["object_mask"].any()
    assert meta["device"] == "cpu" and meta["ms_per_frame"] > 0 and meta["model_cfg"].endswith("tiny_sam2.yaml")


class _RecordingPredictor:
    def __init__(self):
        self.calls: list[dict] = []

    def add_new_points_or_box(self, state, frame_idx, obj_id, points, labels, box=None):
        self.calls.append({"frame": frame_idx, "id": obj_id, "points": points, "labels": labels, "box": box})


def test_prompts_reach_sam2_as_clicks_with_the_tools_as_object_negatives(tiny):
    prompts = Prompts(
        object=ObjectPrompt(points=((30.0, 20.0),), box=(10.0, 5.0, 50.0, 40.0), negative_points=((2.0, 3.0),)),
        tools=(ToolPrompt(name="psm1", jaw_tips=((70.0, 10.0), (72.0, 14.0)), jaw_base=(76.0, 20.0)),
               ToolPrompt(name="psm2", jaw_tips=((5.0, 50.0), (8.0, 52.0)), jaw_base=(12.0, 55.0))),
        space="rectified")
    rec = _RecordingPredictor()
    _stage(tiny)._add_prompts(rec, None, prompts)
    obj, t1, t2 = rec.calls
    assert (obj["id"], t1["id"], t2["id"]) == (1, 2, 3) and {c["frame"] for c in rec.calls} == {0}
    np.testing.assert_array_equal(obj["points"], [[30, 20], [2, 3], [70, 10], [72, 14], [76, 20], [5, 50], [8, 52],
                                                  [12, 55]])
    np.testing.assert_array_equal(obj["labels"], [1, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(obj["box"], [10, 5, 50, 40])
    np.testing.assert_array_equal(t1["points"], [[70, 10], [72, 14], [76, 20]])
    np.testing.assert_array_equal(t1["labels"], [1, 1, 1])
    assert t1["box"] is None
    rec = _RecordingPredictor()
    _stage(tiny, cross_negatives=False)._add_prompts(rec, None, prompts)
    np.testing.assert_array_equal(rec.calls[0]["labels"], [1, 0])


def test_logits_to_masks_object_loses_pixels_claimed_by_a_tool():
    logits = np.full((3, 1, 4, 5), -5.0, np.float32)
    logits[0, 0, :2, :] = 3.0       # object: rows 0-1
    logits[1, 0, 1:3, :2] = 1.0     # tool 0 (id 2): rows 1-2, cols 0-1, overlaps the object at row 1
    logits[2, 0, 3, 4] = 0.5        # tool 1 (id 3): one pixel
    obj, bits = masks_from_logits([1, 2, 3], logits, threshold=0.0, num_tools=2)
    expect_obj = np.zeros((4, 5), bool)
    expect_obj[:2] = True
    expect_obj[1, :2] = False
    np.testing.assert_array_equal(obj, expect_obj)
    assert bits[1, 0] == 1 and bits[2, 1] == 1 and bits[3, 4] == 2 and bits[0, 0] == 0
    assert bits.sum() == 4 * 1 + 2
    obj_hi, _ = masks_from_logits([1, 2, 3], logits, threshold=4.0, num_tools=2)  # the threshold is a logit
    assert not obj_hi.any()


def test_missing_package_checkpoint_and_wrong_files_are_refused_with_the_fix(tiny, tmp_path, monkeypatch):
    cfg_file, ckpt = tiny
    ctx = make_ctx(1, prompts=default_prompts())
    frames = _frames(1)

    def run(**kw):
        cfg = {"checkpoint": str(ckpt), "model_cfg": str(cfg_file), "device": "cpu", **kw}
        return list(MasksSam2(MasksSam2Config(**cfg)).process_frames(ctx, {}, iter(frames)))

    with pytest.raises(PluginUnavailableError, match=r"masks.checkpoint is empty.*sam2.1_hiera_large.pt.*--set "
                                                     r"masks.checkpoint=.*masks: classical"):
        run(checkpoint="")
    with pytest.raises(PluginUnavailableError, match=r"missing.pt' not found \(masks.checkpoint\)"):
        run(checkpoint=str(tmp_path / "missing.pt"))
    garbage = tmp_path / "notes.pt"
    garbage.write_text("not a checkpoint")
    with pytest.raises(PluginUnavailableError, match=r"notes.pt is not a torch checkpoint"):
        run(checkpoint=str(garbage))
    other = tmp_path / "linear.pt"  # a real checkpoint of another model
    torch.save({"model": torch.nn.Linear(3, 2).state_dict()}, other)
    with pytest.raises(PluginUnavailableError, match=r"linear.pt does not fit the SAM 2 model.*set masks.model_cfg"):
        run(checkpoint=str(other))
    with pytest.raises(PluginUnavailableError, match=r"'configs/sam2.1/nope.yaml' is neither.*sam2.1_hiera_l.yaml"):
        run(model_cfg="configs/sam2.1/nope.yaml")
    if not torch.cuda.is_available():
        with pytest.raises(PluginUnavailableError, match=r"masks.device = 'cuda'.*no CUDA GPU.*masks.device=cpu"):
            run(device="cuda")
    with pytest.raises(ConfigError, match="masks.device must be one of"):
        MasksSam2Config(device="gpu")
    monkeypatch.setitem(sys.modules, "sam2", None)  # as if the package were not installed
    with pytest.raises(PluginUnavailableError, match=r"needs the 'sam2' package.*make install.*masks: classical"):
        run()


def test_the_package_configs_resolve_by_name():
    p = resolve_model_cfg("configs/sam2.1/sam2.1_hiera_l.yaml")
    assert p.is_file() and p.parent.name == "sam2.1"


def test_a_new_checkpoint_recomputes_the_masks_through_the_runner(tiny, tmp_path):
    """The checkpoint is part of the masks stage's cache key: same file -> cached; other weights -> computed."""
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    cfg_file, ckpt = tiny
    ep = write_frame_dir_episode(tmp_path / "in" / "ep", SyntheticStereoSpec(width=96, height=72, num_frames=2))
    (ep / "prompts.json").write_text(json.dumps({
        "format": "flowkit.prompts", "version": 1, "frame": 0,
        "object": {"points": [[48, 36]]}, "tools": [{"name": "psm1", "jaw_tips": [[80, 10], [84, 12]],
                                                    "jaw_base": [88, 16]}]}))
    my_ckpt = tmp_path / "weights.pt"
    my_ckpt.write_bytes(ckpt.read_bytes())
    pipe = tmp_path / "sam2.yaml"
    pipe.write_text("name: sam2\nstages:\n  rectify: {impl: opencv, config: {}}\n"
                    f"  masks: {{impl: sam2, config: {{checkpoint: '{my_ckpt}', model_cfg: '{cfg_file}', "
                    "device: cpu}}\n")
    opts = ExtractOptions(pipeline=pipe, input=tmp_path / "in", out=tmp_path / "ds", workers=1)

    def status() -> str:
        r = extract(opts)
        (e,) = r.episodes
        if not e.ok:  # random weights may give an empty frame-0 mask: the stage ran and refused it
            assert "[stage masks] SAM 2 returns an empty object mask" in str(e.error), e.error
            return "ran: empty mask"
        return {s.stage: s.status for s in e.stages}["masks"]

    assert status() == "computed"
    assert status() == "cached"
    write_tiny_sam2(tmp_path / "other", seed=1)
    my_ckpt.write_bytes((tmp_path / "other" / "tiny_sam2.pt").read_bytes())
    assert status() in ("computed", "ran: empty mask")  # other weights: not the cached masks
