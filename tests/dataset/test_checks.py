"""One bad episode among good ones: refused before LeRobot with its reason, the others written."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flowkit.dataset import from_cache
from flowkit.dataset.checks import MIN_FRAMES, check_episode
from flowkit.dataset.meta import read_episode_metas
from flowkit.errors import InputError
from flowkit.etl.runner import EpisodeResult
from tests.dataset.synthetic import IMAGE_HW, make_episode, stereo_frames

HW = IMAGE_HW


def _sliced(name: str, T: int):
    """``make_episode(name)`` cut to its first ``T`` frames (make_episode itself needs T >= 7)."""
    e = make_episode(name)
    kw = {f.name: getattr(e, f.name) for f in dataclasses.fields(e)}
    for k in ("points_obj_m", "count", "queries_smooth_m", "coverage", "visibility", "contact",
              "jaw_midpoint_obj_m", "jaw_closed"):
        kw[k] = np.asarray(kw[k])[:T]
    kw["frames"] = stereo_frames(T, 0)
    return type(e)(**kw)


def _with(e, **changes):
    return dataclasses.replace(e, **changes)


def _nan_cloud(name: str):
    e = make_episode(name)
    pts = np.array(e.points_obj_m)
    pts[3, 5] = np.nan  # within count=N-2
    return _with(e, points_obj_m=pts)


def _contact(name: str, value: float):
    e = make_episode(name)
    c = np.array(e.contact)
    c[4, 1] = value
    return _with(e, contact=c)


def _no_tools(name: str):
    e = make_episode(name)
    T = e.num_frames
    return _with(e, jaw_midpoint_obj_m=np.zeros((T, 0, 3), np.float32), jaw_closed=np.zeros((T, 0), bool))


def test_good_episode_gives_its_layout_and_fps() -> None:
    layout, fps = check_episode(make_episode("good"), image_hw=HW, include_actions=False)
    assert (layout.K, layout.N, layout.H, layout.n_tools, layout.image_hw, fps) == (8, 32, 4, 2, HW, 10)
    # a second episode with fewer queries is fine (the writer pads it), more tools is not
    assert check_episode(make_episode("b", K=5), image_hw=HW, include_actions=False, dataset=(layout, fps))[0] == layout
    with pytest.raises(InputError, match=r"episode 'c': tools is 3 but the dataset's other episodes have 2"):
        check_episode(make_episode("c", n_tools=3), image_hw=HW, include_actions=False, dataset=(layout, fps))
    with pytest.raises(InputError, match=r"'d': fps is 30 but .* have 10"):
        check_episode(make_episode("d", fps=30), image_hw=HW, include_actions=False, dataset=(layout, fps))
    with pytest.raises(InputError, match=r"image size \(h, w\) is \(96, 128\)"):
        check_episode(make_episode("e"), image_hw=(96, 128), include_actions=False, dataset=(layout, fps))


@pytest.mark.parametrize(("make", "message"), [
    (lambda: _sliced("one", 1), rf"'one': has 1 frame\(s\) but a dataset episode needs at least {MIN_FRAMES}"),
    (lambda: _nan_cloud("nan"), r"'nan': object cloud points_obj_m\[3, 5\] is NaN or inf .*--from pointclouds"),
    # NaN/inf contact used to be written as 0/1; EpisodeArrays itself refuses it now
    (lambda: _contact("nanc", np.nan), r"'nanc': contact\[4, 1\] is nan; contact must be a number in \[0, 1\]"),
    (lambda: _contact("infc", np.inf), r"'infc': contact\[4, 1\] is inf; .*\(1 non-finite value\(s\)\)"),
    # a tool-free recording is fine (tests/dataset/test_tool_free.py); contact without a tool is not
    (lambda: _no_tools("bare"), r"'bare': has no tools but contact\[2, 2\] > 0; .*--from contact"),
])
def test_bad_episodes_are_refused_with_the_reason(make, message) -> None:
    with pytest.raises(InputError, match=message):
        check_episode(make(), image_hw=HW, include_actions=False)


def test_nan_outside_count_and_uncovered_queries_are_fine() -> None:
    e = make_episode("ok")  # queries are NaN where not covered, the last tool is NaN at frame 0
    pts = np.array(e.points_obj_m)
    pts[2, -1] = np.nan  # beyond count = N - 2
    check_episode(_with(e, points_obj_m=pts), image_hw=HW, include_actions=False)


def _damaged():
    raise OSError(5, "Input/output error", "cache/episodes/g_damaged_cache/pointclouds/points_obj_m.npy")


def test_one_bad_episode_of_each_kind_beside_good_ones_is_skipped(tmp_path: Path, monkeypatch) -> None:
    """The dataset write refuses the bad ones before LeRobot, marks their results failed, writes the rest."""
    episodes = {"a_good": lambda: make_episode("a_good", seed=0), "b_one_frame": lambda: _sliced("b_one_frame", 1),
                "c_nan_cloud": lambda: _nan_cloud("c_nan_cloud"), "d_no_tools": lambda: _no_tools("d_no_tools"),
                "e_inf_contact": lambda: _contact("e_inf_contact", np.inf),
                "f_good": lambda: make_episode("f_good", seed=1), "g_damaged_cache": _damaged}
    cache = tmp_path / "cache"
    for name in episodes:
        (cache / "episodes" / name).mkdir(parents=True)
        (cache / "episodes" / name / "episode.json").write_text(json.dumps({"image_size": [HW[1], HW[0]], "meta": {}}))
    monkeypatch.setattr(from_cache, "cached_episode_arrays", lambda cache_dir, name, **kw: episodes[name]())
    pipeline = SimpleNamespace(dataset={"horizon": 4, "parallel_encoding": False}, resolved=lambda: {"stages": {}})
    opts = SimpleNamespace(out=tmp_path / "ds", task="t")
    specs = [SimpleNamespace(name=n, path=tmp_path / n) for n in episodes]
    results = [EpisodeResult(episode=n, path=str(tmp_path / n), ok=True) for n in episodes]
    written = from_cache.write_dataset_from_results(results, cache, pipeline, opts, specs)
    assert written.written == ("a_good", "f_good")
    assert sorted(m["source"] for m in read_episode_metas(tmp_path / "ds").values()) == ["a_good", "f_good"]
    status = {r.episode: (r.ok, r.error) for r in results}
    assert status["a_good"] == (True, None) and status["f_good"] == (True, None)
    for name, words in (("b_one_frame", "1 frame(s)"), ("c_nan_cloud", "NaN or inf"), ("d_no_tools", "no tools"),
                        ("e_inf_contact", "is inf"), ("g_damaged_cache", "cannot read its stage cache")):
        ok, error = status[name]
        assert not ok and error.startswith("not written to the dataset: ") and words in error, (name, error)
