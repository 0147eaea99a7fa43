"""Fuzz the input loaders: thousands of generated calibration and prompts files raise only flowkit's errors.

Each file is a valid one (written in the test from a known rig / prompt) with one or two seeded mutations:
structural (a key renamed, dropped or retyped; a number replaced by 1e400, a 400-digit integer, NaN, 0,
a negative or a huge value; a matrix emptied or reshaped) or textual (a byte flipped, the file cut, a line
duplicated). A loader may accept the file or raise a :class:`~flowkit.errors.FlowkitError`; any other
exception (OverflowError, ValueError, KeyError, ...) is a traceback a user would see, and fails the test
with the file that caused it. Seeded, so a failure reproduces.
"""

from __future__ import annotations

import copy
import json
import random
from pathlib import Path
from typing import Any

import pytest
import yaml

from flowkit.calib import load_calibration, load_ros_camera_info_pair
from flowkit.errors import FlowkitError
from flowkit.etl.prompts import load_prompts

from .rigs import make_rig
from .test_loaders import ros_pair, write_opencv

N_STRUCTURAL = 1600
N_TEXTUAL = 800
N_SIDECAR = 200

_BAD_NUMBERS: tuple[Any, ...] = (
    10**400, -(10**400), float("nan"), float("inf"), 0, -1, 1e-300, 1e300, 2**63, True, "12", None, [], {},
    [1, 2], [[1, 2], [3]],
)
_PROMPTS = {
    "format": "flowkit.prompts", "version": 1, "frame": 0,
    "object": {"points": [[40, 36], [30, 30]], "box": [18, 20, 62, 52], "negative_points": [[5, 5]]},
    "tools": [{"name": "psm1", "jaw_tips": [[72, 48], [76, 48]], "jaw_base": [74, 40]}],
}


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every (container path, key) of a JSON-like tree."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((*prefix, i))
            out.extend(_paths(v, (*prefix, i)))
    return out


def _mutate_tree(tree: Any, rng: random.Random) -> Any:
    tree = copy.deepcopy(tree)
    for _ in range(rng.choice((1, 1, 2))):
        paths = _paths(tree)
        if not paths:
            break
        path = rng.choice(paths)
        parent = tree
        for step in path[:-1]:
            parent = parent[step]
        key = path[-1]
        op = rng.random()
        if op < 0.45:
            parent[key] = rng.choice(_BAD_NUMBERS)
        elif op < 0.6 and isinstance(parent, dict):
            value = parent.pop(key)
            if rng.random() < 0.7:  # misspelled, else dropped
                name = str(key)
                i = rng.randrange(len(name) + 1)
                parent[name[:i] + rng.choice("x_s") + name[i + 1:]] = value
        elif op < 0.75 and isinstance(parent[key], list):
            parent[key] = parent[key][: rng.randrange(len(parent[key]) + 1)]
        elif op < 0.85:
            parent[key] = [parent[key]] if rng.random() < 0.5 else {"data": parent[key]}
        elif isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
            parent[key] = parent[key] * rng.choice((-1, 1e-6, 1e6, 1e-3, 1e3, 0))
        else:
            parent[key] = rng.choice(("", "abc", -5, 3.5))
    return tree


def _mutate_text(text: str, rng: random.Random) -> str:
    op = rng.random()
    if op < 0.35:
        cut = rng.randrange(len(text) + 1)
        return text[:cut]
    if op < 0.7:
        chars = list(text)
        for _ in range(rng.randint(1, 4)):
            chars[rng.randrange(len(chars))] = rng.choice('0123456789.-e[]{}:,"\n <>/x\x00\xff')
        return "".join(chars)
    lines = text.splitlines(keepends=True)
    i = rng.randrange(len(lines))
    if op < 0.85:
        return "".join(lines[:i] + [lines[i]] + lines[i:])  # a duplicated line
    digits = "9" * rng.choice((400, 5000))
    return "".join(lines[:i] + [lines[i].replace("0", digits, 1)] + lines[i + 1:])


def _check(load, path: Path, seen: dict[str, int]) -> None:
    try:
        load(path)
        seen["accepted"] += 1
    except FlowkitError:
        seen["refused"] += 1
    except Exception as exc:  # noqa: BLE001 - any other exception is the bug this test looks for
        pytest.fail(f"{type(exc).__name__} (not a FlowkitError) from {path}:\n{path.read_text(errors='replace')[:2000]}"
                    f"\n{exc!r}")


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, Any]:
    """The valid files every mutation starts from."""
    rig = make_rig()
    root = tmp_path_factory.mktemp("fuzz_seeds")
    left, right = ros_pair(rig)
    return {
        "json": rig.to_dict(),
        "ros_left": left,
        "ros_right": right,
        "prompts": _PROMPTS,
        "yaml_text": write_opencv(root / "c.yaml", rig).read_text(),
        "xml_text": write_opencv(root / "c.xml", rig).read_text(),
    }


def _dump_opencv_plain(tree: dict) -> str:
    return yaml.safe_dump(tree, sort_keys=False)


def test_fuzzed_loader_inputs_raise_only_flowkit_errors(tmp_path: Path, seeds: dict[str, Any]) -> None:
    rng = random.Random(12)
    seen = {"accepted": 0, "refused": 0}
    opencv_plain = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in {
        "K1": seeds["json"]["left"]["K"], "D1": seeds["json"]["left"]["D"], "K2": seeds["json"]["right"]["K"],
        "D2": seeds["json"]["right"]["D"], "R": seeds["json"]["R"], "T": seeds["json"]["T_m"],
        "image_size": seeds["json"]["image_size"]}.items()}
    for i in range(N_STRUCTURAL):
        kind = i % 4
        d = tmp_path / f"s{i}"
        d.mkdir()
        if kind == 0:
            p = d / "calibration.json"
            p.write_text(json.dumps(_mutate_tree(seeds["json"], rng)))
            _check(load_calibration, p, seen)
        elif kind == 1:
            p = d / "calib.yaml"
            p.write_text(_dump_opencv_plain(_mutate_tree(opencv_plain, rng)))
            _check(load_calibration, p, seen)
        elif kind == 2:
            lp, rp = d / "left.yaml", d / "right.yaml"
            lp.write_text(yaml.safe_dump(_mutate_tree(seeds["ros_left"], rng), sort_keys=False))
            rp.write_text(yaml.safe_dump(seeds["ros_right"] if rng.random() < 0.5 else
                                         _mutate_tree(seeds["ros_right"], rng), sort_keys=False))
            _check(lambda p, rp=rp: load_ros_camera_info_pair(p, rp), lp, seen)
        else:
            p = d / "prompts.json"
            p.write_text(json.dumps(_mutate_tree(seeds["prompts"], rng)))
            _check(lambda p: load_prompts(p, episode="fuzz"), p, seen)
    texts = (("calibration.json", json.dumps(seeds["json"], indent=1)), ("calib.yaml", seeds["yaml_text"]),
             ("calib.xml", seeds["xml_text"]), ("prompts.json", json.dumps(_PROMPTS, indent=1)))
    for i in range(N_TEXTUAL):
        name, text = texts[i % len(texts)]
        d = tmp_path / f"t{i}"
        d.mkdir()
        p = d / name
        p.write_bytes(_mutate_text(text, rng).encode("utf-8", errors="surrogateescape"))
        loader = (lambda p: load_prompts(p, episode="fuzz")) if name == "prompts.json" else load_calibration
        _check(loader, p, seen)
    # the sidecar files of a recording: meta.json (task string) and fps.txt (frame folders)
    from types import SimpleNamespace

    from flowkit.etl.runner import _read_meta
    from flowkit.io.frames import read_fps_file

    for i in range(N_SIDECAR):
        d = tmp_path / f"m{i}"
        d.mkdir()
        if i % 2:
            (d / "meta.json").write_bytes(_mutate_text('{"task": "pick up the needle", "operator": 3}', rng).encode(
                "utf-8", errors="surrogateescape"))
            _check(lambda p: _read_meta(SimpleNamespace(spec=SimpleNamespace(path=p.parent))), d / "meta.json", seen)
        else:
            (d / "fps.txt").write_bytes(_mutate_text("29.97\n", rng).encode("utf-8", errors="surrogateescape"))
            _check(read_fps_file, d / "fps.txt", seen)
    # the mutations reach both outcomes: most files are refused, some (harmless changes) still load
    assert seen["refused"] > 0.5 * (N_STRUCTURAL + N_TEXTUAL + N_SIDECAR) and seen["accepted"] > 50, seen
