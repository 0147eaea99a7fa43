"""Each task's success check: true for the scripted expert, false for a scripted failure."""

from __future__ import annotations

import numpy as np
import pytest

from flowkit.errors import ConfigError
from flowkit.sim.episode import EpisodeConfig, run_episode
from flowkit.sim.tasks import available_tasks, get_task


def _run(task, camera, mode="success", seed=0, fps=6.0):
    return run_episode(EpisodeConfig(task=task, seed=seed, camera=camera, fps=fps, expert_mode=mode))


def test_registry_lists_the_four_tasks():
    assert available_tasks() == ["bimanual_reveal", "needle_handover", "needle_pickup", "single_reveal"]
    with pytest.raises(ConfigError, match="known tasks"):
        get_task("suturing")


def test_single_reveal_success(reveal_success):
    d = reveal_success
    assert d.outcome.success, d.outcome.reason
    # The flap was held: contact on some nodes while the jaw was closed, never while it was open.
    assert d.contact[..., 0].any()
    assert not d.contact[~d.jaw_closed[:, 0]].any()
    assert d.grasp_points_world_m["psm1"] is not None


def test_single_reveal_fails_without_closing(tiny_camera):
    d = _run("single_reveal", tiny_camera, mode="no_close", seed=1)
    assert not d.outcome.success
    assert not d.contact.any()


def test_needle_pickup_success_and_failure(tiny_camera):
    ok = _run("needle_pickup", tiny_camera)
    assert ok.outcome.success, ok.outcome.reason
    bad = _run("needle_pickup", tiny_camera, mode="no_close")
    assert not bad.outcome.success and "does not hold" in bad.outcome.reason


def test_needle_handover_success_and_wrong_region(tiny_camera):
    ok = _run("needle_handover", tiny_camera)
    assert ok.outcome.success, ok.outcome.reason
    # Ordered transition: psm2 makes contact before psm1 lets go, psm1 has none at the end.
    c1, c2 = ok.contact[..., 0].any(axis=1), ok.contact[..., 1].any(axis=1)
    first2 = int(np.argmax(c2))
    assert c1[first2] and not c1[-1] and c2[-1]
    bad = _run("needle_handover", tiny_camera, mode="wrong_region")
    assert not bad.outcome.success and "outside" in bad.outcome.reason


def test_bimanual_reveal_success(tiny_camera):
    d = _run("bimanual_reveal", tiny_camera)
    assert d.outcome.success, d.outcome.reason
    # Each arm held its own half of the shell: contact on nodes of the -x half for one, the +x half for the other.
    shell_halves = d.tracks_world_m.shape[1] // 2
    held = [np.nonzero(d.contact[..., k].any(axis=0))[0] for k in range(2)]
    assert all(len(h) > 0 for h in held)
    assert {bool(np.all(h < shell_halves)) for h in held} == {True, False}
    assert all(np.all(h < shell_halves) or np.all(h >= shell_halves) for h in held)


def test_bimanual_reveal_fails_without_closing(tiny_camera):
    d = run_episode(EpisodeConfig(task="bimanual_reveal", seed=0, camera=tiny_camera, fps=6.0, expert_mode="no_close"))
    assert not d.outcome.success and d.jaw_closed.shape[1] == 2


def test_needle_handover_needs_the_needle_taken_from_the_giver(monkeypatch):
    # A receiver that picks the needle up from the tissue itself (a learned policy did, seed 900002 in session 9)
    # holds it in the receive region but made no handover: only a grasp that began while the giver held it counts.
    from types import SimpleNamespace

    import flowkit.sim.tasks.needle_handover as nh
    from flowkit.sim.grasp import Grasp

    monkeypatch.setattr(nh, "held_stably", lambda ctx, arm, fps: (True, ""))
    s = 0.5 * (nh.RECEIVE_REGION[0] + nh.RECEIVE_REGION[1])

    def ctx(co_holders):
        taker = SimpleNamespace(holding="needle", grasp=Grasp(object_name="needle", grasp_point_world_m=np.zeros(3),
                                                               arc_param=s, co_holders=co_holders))
        giver = SimpleNamespace(holding=None, grasp=None)
        return SimpleNamespace(active_arms=("psm1", "psm2"), graspers={"psm1": giver, "psm2": taker}, fps=15.0)

    task = get_task("needle_handover")
    assert task.check_success(ctx(("psm1",))).success
    out = task.check_success(ctx(()))
    assert not out.success and "without a handover" in out.reason
