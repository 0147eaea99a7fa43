"""A failed rollout's reason from its events (flowkit.deploy.rollout._classify), on hand-made event lists."""

from __future__ import annotations

from flowkit.deploy.rollout import FAILURE_REASONS, RolloutEvent, _classify


def _info(*kinds, failure=None):
    return {"events": [RolloutEvent(1.0 + i, "psm1", k, "the jaw moved 30.0 mm" if k == "object lost" else "")
                       for i, k in enumerate(kinds)], "failure": failure}


def test_a_lost_object_is_named_before_the_release_it_led_to():
    reason, detail = _classify("psm1 does not hold the needle", _info("close", "grasped", "object lost", "open",
                                                                     "released"))
    assert reason == "object lost"
    assert detail.startswith("psm1 does not hold the needle; psm1 at 3.0 s") and "30.0 mm" in detail
    assert _classify("x", _info("grasped", "open", "released"))[0] == "early release"
    # A slip is the simulator's own finding and comes first; unreachable and a failed prediction before all.
    assert _classify("x", _info("grasped", "object lost", "slipped"))[0] == "slip"
    assert _classify("unreachable: wrist", _info("object lost"))[0] == "unreachable"
    assert _classify("x", _info("object lost", failure=("prediction", "NaN")))[0] == "prediction"
    assert FAILURE_REASONS.index("object lost") < FAILURE_REASONS.index("early release")
