"""Scene cuts (issue 13 §4): known answers on synthetic recordings, and an episode that ends at its cut."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np

from flowkit.etl.runner import ExtractOptions, extract
from flowkit.io.cuts import scene_cuts
from flowkit.testing.synthetic import SyntheticStereoSpec, render_frames, write_frame_dir_episode

SPEC = SyntheticStereoSpec(width=128, height=96, num_frames=6, fx_px=110.0, disparity_px=10.0)


def _lefts(spec):
    return [left for left, _ in render_frames(spec)]


def test_a_cut_to_another_scene_is_found_and_motion_is_not():
    a, b = _lefts(SPEC), _lefts(SyntheticStereoSpec(**{**SPEC.__dict__, "seed": 5}))
    assert scene_cuts(a) == []  # the texture moves 1.5 px per frame: no cut
    (cut,) = scene_cuts(a + b)
    assert cut.frame == 6 and cut.correlation < 0.3  # same colours, another texture
    # the same texture under another light colour: the histogram sees it
    tinted = [np.ascontiguousarray(f[..., ::-1]) for f in a]
    (cut,) = scene_cuts(a + tinted)
    assert cut.frame == 6 and cut.histogram_distance > 0.5
    # fast but smooth camera motion (8 px per frame at 128 px) is not a cut
    fast = [np.roll(a[0], 8 * k, axis=1) for k in range(6)]
    assert scene_cuts(fast) == []


def test_an_episode_ends_at_its_first_scene_cut_with_a_warning(tmp_path):
    ep = write_frame_dir_episode(tmp_path / "in" / "ep", SPEC)
    other = write_frame_dir_episode(tmp_path / "other", SyntheticStereoSpec(**{**SPEC.__dict__, "seed": 5}))
    for side in ("left", "right"):  # frames 6..11 come from another scene
        for k, p in enumerate(sorted((other / side).glob("*.png"))):
            shutil.copy(p, ep / side / f"frame_{6 + k:04d}.png")
    r = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="depth"))
    (e,) = r.episodes
    assert e.ok, e.error
    assert e.num_frames == 6
    (w,) = [w for w in e.warnings if "scene cut" in w]
    assert "scene cut at frame 6" in w and "ends at frame 5 (6 of 12 frames extracted)" in w
    assert "--scene-cuts off" in w
    info = json.loads((r.cache_dir / "episodes" / "ep" / "episode.json").read_text())
    assert info["num_frames"] == 6
    cuts = json.loads((r.cache_dir / "episodes" / "ep" / "scene_cuts.json").read_text())
    assert [c["frame"] for c in cuts["cuts"]] == [6]
    # a second run reuses the cached check and every stage
    again = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds", until="depth"))
    assert {s.status for s in again.episodes[0].stages} == {"cached"}
    # --scene-cuts off: all 12 frames
    off = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in", out=tmp_path / "ds2", until="depth",
                                 scene_cuts="off"))
    assert off.episodes[0].ok and off.episodes[0].num_frames == 12
    assert not any("scene cut" in w for w in off.episodes[0].warnings)
    # a cut at frame 1 leaves nothing to extract: a clear error
    first = write_frame_dir_episode(tmp_path / "in2" / "short", SPEC)
    img = cv2.imread(str(first / "left" / "frame_0000.png"))
    for side in ("left", "right"):
        for p in sorted((first / side).glob("*.png"))[1:]:
            cv2.imwrite(str(p), np.ascontiguousarray(img[:, :, ::-1][::-1]))
    bad = extract(ExtractOptions(pipeline="stereo", input=tmp_path / "in2", out=tmp_path / "ds3", until="depth"))
    assert not bad.episodes[0].ok and "cuts to another scene at frame 1" in bad.episodes[0].error


def test_an_episode_ends_where_its_object_is_lost(tmp_path):
    """Issue 13 §4: a masks stage whose object mask stays empty from frame 4 on ends the episode there (the
    episode is run again on frames 0-3, with a warning); the decision is cached, so a second run starts on the
    shortened episode and reuses every stage."""
    from dataclasses import dataclass

    from flowkit.etl.registry import available, register_stage
    from flowkit.etl.runner import object_lost_from
    from flowkit.etl.stage import FrameStage, StageConfig

    if ("masks", "vanishing_test") not in available("masks"):

        @dataclass(frozen=True, kw_only=True)
        class VanishingConfig(StageConfig):
            lost_from: int = 4

        @register_stage
        class VanishingMasks(FrameStage):
            """Test double: an object mask that is full until ``lost_from`` and empty after."""

            name, impl, version, config_cls = "masks", "vanishing_test", "1", VanishingConfig
            inputs, outputs = ("frames",), ("object_mask",)

            def process_frames(self, ctx, inputs, frames):
                for t, f in enumerate(frames):
                    yield {"object_mask": np.full(f["left"].shape[:2], t < self.config.lost_from, np.uint8)}

    assert object_lost_from(np.array([[1], [1], [0], [0]])) == 2
    assert object_lost_from(np.array([[1], [0], [1]])) is None and object_lost_from(np.zeros((3, 1))) is None
    write_frame_dir_episode(tmp_path / "in" / "ep", SyntheticStereoSpec(**{**SPEC.__dict__, "num_frames": 7}))
    pipe = tmp_path / "p.yaml"
    pipe.write_text("name: p\nstages:\n  rectify: {impl: opencv, config: {}}\n"
                    "  masks: {impl: vanishing_test, config: {}}\n  disparity: {impl: sgbm, config: {}}\n")
    opts = ExtractOptions(pipeline=pipe, input=tmp_path / "in", out=tmp_path / "ds", workers=1)
    r = extract(opts)
    (e,) = r.episodes
    assert e.ok, e.error
    assert e.num_frames == 4
    assert any("object is lost from frame 4" in w and "ends at frame 3" in w for w in e.warnings), e.warnings
    from flowkit.etl.cache import load_array

    assert load_array(r.cache_dir / "episodes" / "ep" / "disparity" / "disparity_px").shape[0] == 4
    again = extract(opts)
    assert again.episodes[0].num_frames == 4
    assert {s.status for s in again.episodes[0].stages} == {"cached"}
    off = extract(ExtractOptions(pipeline=pipe, input=tmp_path / "in", out=tmp_path / "ds2", scene_cuts="off"))
    assert off.episodes[0].num_frames == 7
    from flowkit.etl import registry

    registry._STAGES.pop(("masks", "vanishing_test"), None)  # a test double: not left in the registry
