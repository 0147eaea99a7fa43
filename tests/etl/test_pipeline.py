"""Pipeline files, overrides and config validation."""

from __future__ import annotations

import pytest

from flowkit.errors import ConfigError
from flowkit.etl.pipeline import load_pipeline, pipeline_from_dict
from flowkit.etl.registry import get_stage, register_stage
from flowkit.etl.stages.disparity import SGBMConfig, SGBMDisparityStage


def test_default_pipeline_resolves_with_every_field():
    p = load_pipeline("default")
    assert p.stage_names == ["rectify", "masks", "disparity", "depth", "queries", "tracks2d", "lift3d",
                             "splines", "tools", "contact", "pointclouds"]
    resolved = p.resolved()
    assert resolved["stages"]["disparity"]["impl"] == "sgbm"
    assert resolved["stages"]["disparity"]["config"]["num_disparities"] == 64
    assert "uniqueness_ratio" in resolved["stages"]["disparity"]["config"]


def test_overrides_change_config_and_impl():
    p = load_pipeline("default", ["disparity.num_disparities=96", "disparity.mode=hh", "dataset.horizon=8"])
    cfg = p.stages[p.index("disparity")].config
    assert cfg.num_disparities == 96 and cfg.mode == "hh"
    assert p.dataset["horizon"] == 8


@pytest.mark.parametrize("override, message", [
    ("disparity.num_disparities=50", "multiple of 16"),
    ("disparity.block_size=4", "odd"),
    ("disparity.nonsense=1", "unknown field"),
    ("disparity.impl=nope", "unknown implementation 'nope'"),
    ("nostage.x=1", "not in the pipeline"),
    ("disparity", "SECTION.FIELD=VALUE"),
    ("disparity.block_size=abc", "expected an integer"),
])
def test_bad_overrides_name_the_field(override, message):
    with pytest.raises(ConfigError, match=message):
        load_pipeline("default", [override])


def test_stage_order_is_checked():
    raw = {"stages": {"depth": {"impl": "stereo"}, "disparity": {"impl": "sgbm"}}}
    with pytest.raises(ConfigError, match="must come earlier"):
        pipeline_from_dict(raw)


def test_registering_twice_raises():
    assert get_stage("disparity", "sgbm") is SGBMDisparityStage

    class Other(SGBMDisparityStage):
        pass

    with pytest.raises(ValueError, match="already registered"):
        register_stage(Other)


def test_configs_are_frozen_and_hashable_to_json():
    cfg = SGBMConfig()
    with pytest.raises(Exception):
        cfg.block_size = 7  # type: ignore[misc]
    assert SGBMConfig.from_dict(cfg.to_dict()) == cfg
