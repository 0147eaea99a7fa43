"""schemas/*.schema.json as the validators of prompts.json and calibration.json: every kind of violation gives
a message that names the file, the field (as a JSON path) and the fix."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
import pytest

from flowkit.calib import load_calibration
from flowkit.calib.stereo import MAX_IMAGE_PX, MIN_IMAGE_PX, VALID_DISTORTION_LENGTHS, StereoCalibration
from flowkit.errors import CalibrationError, InputError
from flowkit.etl.prompts import load_prompts
from flowkit.schemas import json_path, load_schema, schema_problem

PROMPTS = {
    "format": "flowkit.prompts", "version": 1, "frame": 0,
    "object": {"points": [[40, 36]], "box": [18, 20, 62, 52]},
    "tools": [{"name": "psm1", "jaw_tips": [[72, 48], [76, 48]], "jaw_base": [74, 40]},
              {"name": "psm2", "jaw_tips": [[12, 48], [16, 48]], "jaw_base": [14, 40]}],
}


def _calib() -> dict:
    K = [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]]
    return StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), image_size=(320, 240), R=np.eye(3),
                             T=[-0.005, 0.0, 0.0]).to_dict()


def _edit(d: dict, path: tuple, value=None, *, delete: bool = False, rename: str | None = None) -> dict:
    d = copy.deepcopy(d)
    node = d
    for p in path[:-1]:
        node = node[p]
    if delete:
        del node[path[-1]]
    elif rename is not None:
        node[rename] = node.pop(path[-1])
    else:
        node[path[-1]] = value
    return d


# (violation class, edit, field path in the message, words of the problem, words of the fix)
PROMPT_CASES = [
    ("missing field", {"path": ("tools", 1, "jaw_base"), "delete": True}, "tools[1].jaw_base", "missing",
     'add "jaw_base": the jaw base'),
    ("wrong type", {"path": ("tools", 1, "name"), "value": 7}, "tools[1].name", "7 is not a string",
     "give the arm's name"),
    ("wrong type of a nested array", {"path": ("object", "box"), "value": [18, "a", 62, 52]}, "object.box[1]",
     '"a" is not a number', "give [u0, v0, u1, v1]"),
    ("out of range", {"path": ("object", "points"), "value": [[40, 36], [1e9, 3]]}, "object.points[1][0]",
     "1e+09 is above the maximum 32768", "give a [u, v] pair of pixel coordinates"),
    ("bad constant", {"path": ("version",), "value": 2}, "version", "is 2, not 1", "give 1, the version"),
    ("unknown key", {"path": ("tools", 1, "jaw_tips"), "rename": "jaw_tip"}, "tools[1].jaw_tip",
     "unknown key 'jaw_tip' (did you mean 'jaw_tips'?)", 'rename or remove it (keys starting with "_"'),
    ("too few items", {"path": ("tools", 1, "jaw_tips"), "value": [[12, 48]]}, "tools[1].jaw_tips",
     "[[12, 48]] has 1 item but needs at least 2", "give the tips of jaw branch 1 and 2"),
    ("too many items", {"path": ("object", "box"), "value": [1, 2, 3, 4, 5]}, "object.box",
     "has 5 items but allows at most 4", "give [u0, v0, u1, v1]"),
]


@pytest.mark.parametrize(("kind", "edit", "field", "problem", "fix"), PROMPT_CASES, ids=[c[0] for c in PROMPT_CASES])
def test_every_prompts_violation_names_file_field_and_fix(tmp_path, kind, edit, field, problem, fix):
    path = tmp_path / "ep3" / "prompts.json"
    path.parent.mkdir()
    path.write_text(json.dumps(_edit(PROMPTS, **edit)))
    with pytest.raises(InputError) as exc:
        load_prompts(path, episode="ep3")
    msg = str(exc.value)
    assert msg.startswith(f"{path} (episode ep3): {field}: "), msg
    assert problem in msg and fix in msg, msg


CALIB_CASES = [
    ("missing field", {"path": ("right", "K"), "delete": True}, "right.K", "missing key 'right.K'",
     "give the intrinsics [[fx, s, cx]"),
    ("wrong type", {"path": ("image_size",), "value": [320.5, 240]}, "image_size[0]", "320.5 is not an integer",
     "give [width, height] of one eye in pixels"),
    ("wrong shape of a nested array", {"path": ("R",), "value": [[1, 0, 0], [0, 1], [0, 0, 1]]}, "R[1]",
     "[0, 1] has 2 items but needs at least 3", "give the 3x3 rotation"),
    ("out of range", {"path": ("image_size",), "value": [8, 240]}, "image_size[0]", "8 is below the minimum 16",
     "two integers from 16 to 32768"),
    ("bad constant", {"path": ("format",), "value": "kalibr"}, "format",
     'format is "kalibr", not "flowkit.stereo_calibration"', "give \"flowkit.stereo_calibration\""),
    ("unknown key", {"path": ("left", "D"), "rename": "dist"}, "left.dist", "unknown key 'dist' (valid keys: K, D)",
     "rename or remove it; write it with StereoCalibration.save()"),
    ("bad length", {"path": ("left", "D"), "value": [0.1, 0.2, 0.0]}, "left.D",
     "[0.1, 0.2, 0.0] has 3 items, a length this field does not take", "0, 4, 5, 8, 12 or 14 numbers"),
]


@pytest.mark.parametrize(("kind", "edit", "field", "problem", "fix"), CALIB_CASES, ids=[c[0] for c in CALIB_CASES])
def test_every_calibration_violation_names_file_field_and_fix(tmp_path, kind, edit, field, problem, fix):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(_edit(_calib(), **edit)))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(path)
    msg = str(exc.value)
    assert f"({path}: {field}); " in msg, msg
    assert problem in msg and fix in msg, msg


def test_checks_no_schema_can_state_stay_beside_it(tmp_path):
    """A reflection passes the schema (nine numbers) and is refused by the hand-written rotation check."""
    d = _edit(_calib(), ("R",), [[1, 0, 0], [0, 1, 0], [0, 0, -1]])
    assert schema_problem(d, "calibration") is None
    with pytest.raises(CalibrationError, match=r"R is not a rotation matrix .*a reflection\) \(c\.json: R\)"):
        StereoCalibration.from_dict(d, source="c.json")
    p = _edit(PROMPTS, ("tools", 1, "name"), "psm1")  # unique names: a schema cannot say it of one field
    assert schema_problem(p, "prompts") is None
    path = tmp_path / "prompts.json"
    path.write_text(json.dumps(p))
    with pytest.raises(InputError, match=r"tools\[1\]\.name: tool name 'psm1' is used twice; give each tool its own"):
        load_prompts(path, episode="e")


def test_several_problems_are_counted_and_the_shallowest_is_named(tmp_path):
    bad = _edit(_edit(PROMPTS, ("object", "points"), [["a", 1]]), ("frame",), 4)
    problem = schema_problem(bad, "prompts")
    assert (problem.field, problem.keyword, problem.others) == ("frame", "const", 1)


def test_the_schemas_hold_the_ranges_every_format_uses():
    """One source of truth: the constants StereoCalibration applies to OpenCV/ROS/sksurgery files come from
    the JSON schema."""
    schema = load_schema("calibration")
    assert (MIN_IMAGE_PX, MAX_IMAGE_PX) == (16, 32768) == (
        schema["properties"]["image_size"]["items"]["minimum"], schema["properties"]["image_size"]["items"]["maximum"])
    assert VALID_DISTORTION_LENGTHS == (0, 4, 5, 8, 12, 14)


def test_schemas_come_from_the_data_folder():
    from flowkit.resources import data_dir

    assert load_schema("prompts") == json.loads((data_dir("schemas") / "prompts.schema.json").read_text())
    assert json_path(["tools", 1, "box"]) == "tools[1].box" and json_path([]) == "<root>"
    assert re.fullmatch(r".*schemas", str(data_dir("schemas"))) and Path(data_dir("schemas")).is_dir()
