"""A tool-free recording (tissue motion only, ``"tools": []``) makes a dataset with flow and no tool features."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from flowkit.dataset import keys
from flowkit.dataset.checks import check_episode
from flowkit.dataset.reader import load_dataset
from flowkit.dataset.validate import validate
from flowkit.errors import InputError
from tests.dataset.synthetic import make_episode


def _tool_keys(item) -> list[str]:
    return [k for k in item if k.startswith("observation.tool")]


def test_tool_free_episode_checks_and_contact_without_a_tool_is_refused():
    ep = make_episode("tissue", n_tools=0)
    layout, _ = check_episode(ep, image_hw=(48, 64), include_actions=False)
    assert layout.n_tools == 0
    contact = ep.contact.copy()
    contact[2, 1] = 0.9
    with pytest.raises(InputError, match=r"no tools but contact\[2, 1\] > 0.*--from contact"):
        check_episode(replace(ep, contact=contact), image_hw=(48, 64), include_actions=False)


def test_tool_free_recording_end_to_end(tmp_path):
    """``flowkit extract`` on a frame-folder recording whose prompts have ``"tools": []``; failed at the
    dataset writer before ("has no tools, so no jaw to take contact from")."""
    from flowkit.etl.runner import ExtractOptions, extract
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    spec = SyntheticStereoSpec(width=128, height=96, num_frames=12, fx_px=110.0, disparity_px=10.0,
                               shift_px_per_frame=0.7)
    ep = write_frame_dir_episode(tmp_path / "in" / "tissue", spec)
    (ep / "prompts.json").write_text(json.dumps({
        "format": "flowkit.prompts", "version": 1, "frame": 0,
        "object": {"points": [[64, 48]], "box": [34, 22, 94, 74]}, "tools": []}))
    r = extract(ExtractOptions(input=tmp_path / "in", out=tmp_path / "ds"))
    assert r.ok, [e.error for e in r.episodes]
    report = validate(tmp_path / "ds")  # the schema allows n_tools 0
    assert report.ok, report.issues
    assert json.loads((tmp_path / "ds" / "meta" / "flowkit" / "dataset.json").read_text())["n_tools"] == 0
    ds = load_dataset(tmp_path / "ds")
    assert ds.num_episodes == 1 and len(ds) == spec.num_frames
    item = ds[2]
    assert _tool_keys(item) == []
    assert float(item[keys.CONTACT].abs().max()) == 0.0
    # the texture moves -u by 0.7 px/frame at depth fx B / d = 55 mm: -0.35 mm per frame along x
    flow = item[keys.CONTACT_FLOW].numpy()
    assert np.abs(flow[..., 3]).max() == 0.0  # the contact channel: absent, written as 0
    valid = item[keys.CONTACT_FLOW_VALID].numpy() > 0
    assert valid[:, 0].sum() >= 4
    dx1 = np.median(flow[:, 0, 0][valid[:, 0]])
    assert dx1 == pytest.approx(-0.7 * 0.055 / 110.0, rel=0.3)
