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
