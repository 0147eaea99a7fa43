"""prompts.json loading and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowkit.errors import InputError
from flowkit.etl.prompts import load_prompts

from .synth import make_ctx

GOOD = {
    "format": "flowkit.prompts",
    "version": 1,
    "frame": 0,
    "object": {"points": [[40, 36], [30, 30]], "box": [18, 20, 62, 52], "negative_points": [[5, 5]]},
    "tools": [{"name": "psm1", "jaw_tips": [[72, 48], [76, 48]], "jaw_base": [74, 40]}],
}


def _write(tmp_path, data) -> object:
    p = tmp_path / "prompts.json"
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_load_good(tmp_path):
    p = load_prompts(_write(tmp_path, GOOD), episode="ep0")
    assert p.object.points == ((40.0, 36.0), (30.0, 30.0))
    assert p.object.box == (18.0, 20.0, 62.0, 52.0)
    assert p.tool_names == ("psm1",)
    np.testing.assert_array_equal(p.tools[0].keypoints(), [[72, 48], [76, 48], [74, 40]])
    p.check_inside(96, 72)
    assert p.to_dict()["object"]["points"] == [[40.0, 36.0], [30.0, 30.0]]


def test_missing_file_names_file_episode_and_fix(tmp_path):
    with pytest.raises(InputError, match=r"prompts\.json.*episode ep7.*not found.*write prompts\.json"):
        load_prompts(tmp_path / "prompts.json", episode="ep7")


def test_bad_json(tmp_path):
    with pytest.raises(InputError, match="episode ep0.*not valid JSON"):
        load_prompts(_write(tmp_path, "{nope"), episode="ep0")


def test_missing_object_prompt(tmp_path):
    bad = {k: v for k, v in GOOD.items() if k != "object"}
    with pytest.raises(InputError, match=r"episode ep0.*object: missing.*add \"object\""):
        load_prompts(_write(tmp_path, bad), episode="ep0")
    with pytest.raises(InputError, match="object.points: no positive point"):
        load_prompts(_write(tmp_path, {**GOOD, "object": {"points": []}}), episode="ep0")


def test_malformed_fields(tmp_path):
    with pytest.raises(InputError, match=r"tools\[0\].jaw_tips: has 1 points"):
        load_prompts(_write(tmp_path, {**GOOD, "tools": [{"name": "a", "jaw_tips": [[1, 2]], "jaw_base": [1, 1]}]}), episode="e")
    with pytest.raises(InputError, match="object.box"):
        load_prompts(_write(tmp_path, {**GOOD, "object": {"points": [[1, 1]], "box": [5, 5, 1, 1]}}), episode="e")
    with pytest.raises(InputError, match="frame"):
        load_prompts(_write(tmp_path, {**GOOD, "frame": 3}), episode="e")


def test_point_outside_image(tmp_path):
    p = load_prompts(_write(tmp_path, {**GOOD, "object": {"points": [[100, 36]]}}), episode="ep0")
    with pytest.raises(InputError, match=r"episode ep0.*object.points \(100, 36\) is outside the 96x72"):
        p.check_inside(96, 72)


def test_to_rectified_on_an_ideal_rig_is_the_identity(tmp_path):
    ctx = make_ctx(1)
    p = load_prompts(_write(tmp_path, GOOD), episode="ep0")
    r = p.to_rectified(ctx.calibration, ctx.rect)
    assert r.space == "rectified"
    np.testing.assert_allclose(r.object.points, p.object.points, atol=1e-6)
    np.testing.assert_allclose(r.tools[0].keypoints(), p.tools[0].keypoints(), atol=1e-6)
    assert r.to_rectified(ctx.calibration, ctx.rect) is r
