"""Batch bookkeeping of flowkit deploy: Wilson intervals, segment merging, checkpoint checks."""

import numpy as np
import pytest

from flowkit.control.controller import ControlChunk, Waypoint
from flowkit.deploy.config import DeployConfig
from flowkit.deploy.rollout import _segments, _turned
from flowkit.deploy.run import check_checkpoint, summarize, wilson_interval
from flowkit.errors import ConfigError, InputError


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    s = summarize([{"success": True}, {"success": False, "reason": "slip"}, {"success": False, "reason": "slip"}])
    assert (s.successes, s.trials, s.reasons) == (1, 3, {"slip": 2})


class _Arm:
    def __init__(self, x):
        self.T = np.eye(4)
        self.T[0, 3] = x

    def tip_pose(self):
        return self.T


def _wp(x, d, jaw=None, label=""):
    T = np.eye(4)
    T[0, 3] = x
    return Waypoint(T_obj_tip=T, duration_s=d, jaw=jaw, label=label)


def test_segments_cut_at_every_arm_boundary_and_interpolate(monkeypatch):
    from flowkit.deploy import rollout

    monkeypatch.setattr(rollout, "reachable_approach", lambda arm, poses: poses)  # no IK in this test
    arms = {"a": _Arm(0.0), "b": _Arm(1.0)}
    chunk = ControlChunk(waypoints={"a": [_wp(1.0, 1.0, "open"), _wp(2.0, 1.0, "close")],
                                    "b": [_wp(1.5, 0.5)]}, decisions={})
    segs = _segments(chunk, arms, origin=np.zeros(3))
    assert [round(s.duration_s, 6) for s in segs] == [0.5, 0.5, 1.0]
    assert segs[0].jaw == {"a": "open"} and segs[1].jaw == {} and segs[2].jaw == {"a": "close"}
    assert segs[0].targets["a"][0, 3] == pytest.approx(0.5)  # halfway along a's first waypoint
    assert segs[0].targets["b"][0, 3] == pytest.approx(1.5)
    assert "b" not in segs[1].targets  # b's waypoints ended: it holds
    assert segs[2].targets["a"][0, 3] == pytest.approx(2.0)


def test_turn_about_the_approach_axis_keeps_the_axis_and_position():
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.02, 0.03]
    U = _turned(T, np.pi / 2)
    assert np.allclose(U[:3, 2], T[:3, 2]) and np.allclose(U[:3, 3], T[:3, 3])
    assert np.allclose(U[:3, 0], [0, 1, 0])


def test_config_refuses_unknown_task_viewpoint_and_perception():
    with pytest.raises(ConfigError, match="needle_pickup"):
        DeployConfig(task="needle_pickop")
    with pytest.raises(ConfigError, match="viewpoint"):
        DeployConfig(task="needle_pickup", viewpoint="top")
    with pytest.raises(ConfigError, match="perception"):
        DeployConfig(task="needle_pickup", perception="gt")
    with pytest.raises(ConfigError, match="model_noise_scale"):
        DeployConfig(task="needle_pickup", model_noise_scale=-1.0)


def test_a_dataset_or_an_empty_folder_is_not_a_checkpoint(tmp_path):
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text("{}")
    with pytest.raises(InputError, match="dataset, not a checkpoint"):
        check_checkpoint(DeployConfig(task="needle_pickup", checkpoint=ds))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a checkpoint"):
        check_checkpoint(DeployConfig(task="needle_pickup", checkpoint=tmp_path / "empty"))
    with pytest.raises(InputError, match="needs --checkpoint"):
        check_checkpoint(DeployConfig(task="needle_pickup"))
    # object_flow drives a generator checkpoint too: the same checks (flowkit eval relied on them before deploy did)
    with pytest.raises(InputError, match="dataset, not a checkpoint"):
        check_checkpoint(DeployConfig(task="needle_pickup", policy="object_flow", checkpoint=ds))
    with pytest.raises(InputError, match="--policy object_flow needs --checkpoint"):
        check_checkpoint(DeployConfig(task="needle_pickup", policy="object_flow"))


def test_a_rollout_that_breaks_is_recorded_as_a_failure_not_raised(monkeypatch):
    import flowkit.deploy.rollout as rollout

    def boom(*a, **k):
        raise RuntimeError("scene exploded")

    monkeypatch.setattr(rollout, "_run_rollout", boom)
    r = rollout.run_rollout(DeployConfig(task="needle_pickup", policy="oracle", perception="true"), 3)
    assert (r.success, r.reason, r.seed) == (False, "error", 3) and "scene exploded" in r.detail
    assert r.record()["reason"] == "error"
