"""ControllerConfig validation and the tau_off default."""

from __future__ import annotations

import dataclasses

import pytest

from flowkit.control.config import ControllerConfig
from flowkit.errors import ConfigError


def test_tau_off_defaults_to_tau_on_and_is_hashable():
    cfg = ControllerConfig(tau_on=0.6)
    assert cfg.tau_off == 0.6
    assert ControllerConfig(tau_on=0.6, tau_off=0.4).tau_off == 0.4
    assert hash(cfg) == hash(ControllerConfig(tau_on=0.6))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.tau_on = 0.3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tau_on": 1.0}, "tau_on"),
        ({"tau_on": 0.5, "tau_off": 0.6}, "tau_off"),  # hysteresis needs tau_off <= tau_on
        ({"tau_off": 0.0}, "tau_off"),
        ({"cluster_radius_m": 0.0}, "cluster_radius_m"),
        ({"step_duration_s": float("nan")}, "step_duration_s"),
        ({"replan_steps": 0}, "replan_steps"),
        ({"min_cluster_size": 1.5}, "min_cluster_size"),
        ({"approach_standoff_m": -0.001}, "approach_standoff_m"),
        ({"collinear_ratio": 1.0}, "collinear_ratio"),
        ({"approach_tilt": 1.2}, "approach_tilt"),
        ({"up_dir_obj": (0.0, 0.0, 0.0)}, "up_dir_obj"),
        ({"normal_neighbors": 2}, "normal_neighbors"),
    ],
)
def test_bad_values_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=f"ControllerConfig.{field}"):
        ControllerConfig(**kwargs)


def test_kw_only():
    with pytest.raises(TypeError):
        ControllerConfig(0.5)  # type: ignore[misc]
