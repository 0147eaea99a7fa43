"""summarize(): known figures of the synthetic episodes."""

from __future__ import annotations

from rich.console import Console

from flowkit.dataset import keys
from flowkit.dataset.summary import render_summary, summarize


def test_summarize_known_case(action_dataset):
    s = summarize(action_dataset)
    assert (s.num_episodes, s.num_frames, s.fps) == (2, 16, 10)
    assert set(s.tasks) == {"grasp and lift the tissue", "suture"}
    assert s.features[keys.CONTACT_FLOW] == ("float32", (8, 4, 4))
    assert s.features[keys.STATE] == ("float32", (16,))
    assert s.layout["K"] == 8 and s.layout["n_arms"] == 2
    ep = s.episodes[1]
    assert (ep.index, ep.source, ep.task, ep.frames) == (1, "rec_b", "suture", 8)
    # synthetic: query 0 uncovered in the last 2 frames, query 1 invisible at t=1 (61 of 64 visible),
    # max contact crosses 0.5 at t=3 (query 2) and again at t=6 (query 3)
    assert ep.queries_lost == 1 / 8
    assert ep.mean_visibility == 61 / 64
    assert ep.contact_events == 2
    # valid (t, k, h): q1..q7 valid for t + h < 8 -> 7 * (7+6+5+4) = 154; q0 covered t<6 -> 5+4+3+2 = 14
    assert ep.valid_target_fraction == (154 + 14) / (8 * 8 * 4)


def test_render_summary_text(action_dataset):
    console = Console(record=True, width=200)
    console.print(render_summary(summarize(action_dataset)))
    text = console.export_text()
    assert "2 episodes, 16 frames at 10 fps" in text
    assert "rec_b" in text and "suture" in text and "12.5%" in text
    assert keys.CONTACT_FLOW in text
