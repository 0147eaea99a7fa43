"""prompts.json loading and validation."""

from __future__ import annotations

import json
import re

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
    with pytest.raises(InputError, match=r"object.points: \[\] has 0 items but needs at least 1; give positive clicks"):
        load_prompts(_write(tmp_path, {**GOOD, "object": {"points": []}}), episode="ep0")


def test_malformed_fields(tmp_path):
    with pytest.raises(InputError, match=r"tools\[0\].jaw_tips: \[\[1, 2\]\] has 1 item but needs at least 2; give the tips"):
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


@pytest.mark.parametrize(("path", "key", "near"), [
    ((), "tool", "'tools'"),  # a "tool" list used to give zero tools without a word
    ((), "objects", "'object'"),
    (("object",), "point", "'points'"),
    (("object",), "negative_point", "'negative_points'"),
    (("tools", 0), "jaw_tip", "'jaw_tips'"),
    (("tools", 0), "colour", "valid keys: name, jaw_tips, jaw_base"),
])
def test_unknown_keys_are_refused_with_the_nearest_valid_name(tmp_path, path, key, near):
    data = json.loads(json.dumps(GOOD))
    node = data
    for step in path:
        node = node[step]
    node[key] = node.pop(key + "s", node.pop(key[:-1], []))  # rename (or add) the key
    where = ".".join(str(s) for s in path).replace(".0", "[0]")
    where = f"{where}." if where else ""
    with pytest.raises(InputError, match=rf"episode ep0\): {re.escape(where + key)}: unknown key '{key}' \(.*"
                                         rf"{re.escape(near)}"):
        load_prompts(_write(tmp_path, data), episode="ep0")


def test_comment_keys_are_allowed(tmp_path):
    data = {**GOOD, "_comment": "clicked by A.", "object": {**GOOD["object"], "_note": "needle"}}
    assert load_prompts(_write(tmp_path, data), episode="ep0").object.points == ((40.0, 36.0), (30.0, 30.0))


@pytest.mark.parametrize("text", [
    '{"object": {"points": [[1' + "0" * 400 + ', 3]]}}',  # an integer too large for a float
    '{"object": {"points": [[40, 36]], "box": [1' + "0" * 400 + ', 0, 5, 5]}}',
    '{"object": {"points": [[' + "1" * 5000 + ', 3]]}}',  # beyond Python's int-parsing digit limit
    "[" * 100000 + "]" * 100000,  # nesting deeper than the parser's recursion limit
])
def test_numbers_out_of_range_are_input_errors(tmp_path, text):
    with pytest.raises(InputError, match=r"prompts\.json \(episode ep0\)"):
        load_prompts(_write(tmp_path, text), episode="ep0")


def test_object_mask_on_the_background_is_refused(tmp_path):
    p = load_prompts(_write(tmp_path, GOOD), episode="ep0")
    mask = np.zeros((72, 96), bool)
    mask[20:52, 18:62] = True  # 20 % of the image, away from the borders: an object
    p.check_object_mask(mask)
    border_to_border = mask.copy()
    border_to_border[36, :] = True
    border_to_border[:, 40] = True
    with pytest.raises(InputError, match=r"look like clicks on the background.*reaches all four image borders"):
        p.check_object_mask(border_to_border)
    mask[:] = True
    with pytest.raises(InputError, match=r"covers 100 % of the 96x72 image; click on the object itself"):
        p.check_object_mask(mask)


def test_box_crossing_the_border_is_clipped_with_a_warning(tmp_path):
    from dataclasses import replace

    from flowkit.etl.prompts import PromptWarning
    from flowkit.etl.stages.masks import rectified_prompts

    path = _write(tmp_path, {**GOOD, "object": {"points": [[40, 36]], "box": [-12, 20, 62, 90]}})
    p = load_prompts(path, episode="ep3")
    clipped, message = p.clipped_to(96, 72)
    assert clipped.object.box == (0.0, 20.0, 62.0, 71.0)
    assert message is not None and str(path) in message and "episode ep3" in message
    assert "object.box [-12, 20, 62, 90]" in message and "clipped to [0, 20, 62, 71]" in message
    with pytest.warns(PromptWarning, match=r"object.box \[-12, 20, 62, 90\] crosses.*clipped to \[0, 20, 62, 71\]"):
        p.check_inside(96, 72)  # warns, does not raise
    # the stages get the clipped box, in rectified pixels (the identity on this rig)
    ctx = replace(make_ctx(1, episode="ep3"), prompts=p)
    with pytest.warns(PromptWarning):
        r = rectified_prompts(ctx, "masks")
    np.testing.assert_allclose(r.object.box, (0.0, 20.0, 62.0, 71.0), atol=1e-6)
    # a box inside is left alone, silently
    assert load_prompts(_write(tmp_path, GOOD), episode="ep0").clipped_to(96, 72)[1] is None


def test_box_wholly_outside_the_image_is_refused(tmp_path):
    p = load_prompts(_write(tmp_path, {**GOOD, "object": {"points": [[40, 36]], "box": [100, 10, 140, 30]}}),
                     episode="ep4")
    with pytest.raises(InputError, match=r"prompts\.json \(episode ep4\): object.box \[100, 10, 140, 30\] lies outside "
                                         r"the 96x72 raw left image"):
        p.check_inside(96, 72)
