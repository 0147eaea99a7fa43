"""Pipeline files, overrides and config validation."""

from __future__ import annotations

import dataclasses

import pytest

from flowkit.errors import ConfigError
from flowkit.etl.pipeline import load_pipeline, pipeline_from_dict
from flowkit.etl.registry import get_stage, register_stage
from flowkit.etl.stages.disparity import SGBMConfig, SGBMDisparityStage


def test_default_pipeline_resolves_with_every_field():
    p = load_pipeline("default")
    # tools before splines: the jaw carry (splines.carry_radius_mm) reads the tools stage
    assert p.stage_names == ["rectify", "masks", "disparity", "depth", "queries", "tracks2d", "lift3d",
                             "tools", "splines", "contact", "pointclouds"]
    resolved = p.resolved()
    assert resolved["stages"]["disparity"]["impl"] == "sgbm"
    # the search range comes from each episode's calibration over the working distance (issue 13)
    assert resolved["stages"]["disparity"]["config"]["num_disparities"] is None
    assert list(resolved["stages"]["disparity"]["config"]["working_distance_mm"]) == [30.0, 200.0]
    assert "uniqueness_ratio" in resolved["stages"]["disparity"]["config"]


def test_overrides_change_config_and_impl():
    p = load_pipeline("default", ["disparity.num_disparities=96", "disparity.mode=hh", "dataset.horizon=8"])
    cfg = p.stages[p.index("disparity")].config
    assert cfg.num_disparities == 96 and cfg.mode == "hh"
    assert p.dataset["horizon"] == 8


def test_changing_the_impl_drops_the_files_fields_the_new_impl_lacks():
    """--set disparity.impl=raft on the default pipeline: SGBM's block_size/mode go, the shared use_roi stays, and
    a field given by --set is kept (and refused by name when the new impl lacks it)."""
    from flowkit.etl.stages.raft import RaftDisparityConfig

    p = load_pipeline("default", ["disparity.impl=raft", "disparity.checkpoint=/w/raft.pth"])
    spec = p.stages[p.index("disparity")]
    assert spec.impl == "raft" and isinstance(spec.config, RaftDisparityConfig)
    assert spec.config.checkpoint == "/w/raft.pth" and spec.config.use_roi is True
    with pytest.raises(ConfigError, match="block_size"):
        load_pipeline("default", ["disparity.block_size=7", "disparity.impl=raft"])
    with pytest.raises(ConfigError, match="block_size"):
        load_pipeline("default", ["disparity.impl=raft", "disparity.block_size=7"])
    same = load_pipeline("default", ["disparity.impl=sgbm"])  # the same impl keeps the file's fields
    assert same.stages[same.index("disparity")].config.mode == "sgbm_3way"
    raw = {"stages": {"rectify": {"impl": "opencv"}, "disparity": {"impl": "sgbm", "config": {"block_size": 7}}}}
    back = pipeline_from_dict(raw, overrides=["disparity.impl=raft", "disparity.impl=sgbm"])  # away and back
    assert back.stages[back.index("disparity")].config.block_size == 7
    away = pipeline_from_dict(raw, overrides=["disparity.impl=raft"])
    assert away.stages[away.index("disparity")].impl == "raft"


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
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.block_size = 7  # type: ignore[misc]
    assert SGBMConfig.from_dict(cfg.to_dict()) == cfg


def test_pixel_lengths_scale_with_the_image_width():
    p = load_pipeline("default")
    assert p.reference_width_px == 640
    assert p.at_image_width(640) is p  # the reference width: the same configs, the same cache keys
    half = p.at_image_width(320)
    lk = half.stages[half.index("tracks2d")].config
    assert (lk.win_size_px, lk.jaw_win_size_px) == (7, 17)  # smallest odd side covering 5.5 and 15.5
    assert (lk.patch_radius_px, lk.search_radius_px) == (3, 2)  # 2.5 rounded half up, 2
    # Error thresholds stay (LK's error is a fraction of a pixel at any size), as do non-pixel fields and 0.
    assert (lk.fb_threshold_px, lk.motion_tol_px) == (1.0, 3.0)
    assert lk.tool_margin_px == 0 and lk.ncc_min == 0.85
    tools = half.stages[half.index("tools")].config
    assert (tools.mask_radius_px, tools.window_radius_px) == (3, 1)
    assert tools.jaw_length_mm == 10.0  # millimetres are not pixels
    assert half.stages[half.index("contact")].config.mask_radius_px == 3  # the same radius as the tools'
    # Every other stage is unchanged, and a larger image scales up.
    for a, b in zip(p.stages, half.stages):
        if a.name not in ("tracks2d", "tools", "contact"):
            assert a.config == b.config
    big = p.at_image_width(1280).stages[p.index("tracks2d")].config
    assert (big.win_size_px, big.jaw_win_size_px, big.patch_radius_px) == (23, 63, 10)
    # Overrides are at the reference width too; null makes pixel lengths absolute.
    over = load_pipeline("default", ["tracks2d.win_size_px=15"]).at_image_width(320)
    assert over.stages[over.index("tracks2d")].config.win_size_px == 9
    absolute = load_pipeline("default", ["pixel_scale.reference_width_px=null"])
    assert absolute.reference_width_px is None and absolute.at_image_width(320) is absolute
    assert absolute.resolved()["pixel_scale"] == {"reference_width_px": None}


@pytest.mark.parametrize("value, message", [("0", "positive integer"), ("abc", "positive integer"),
                                            ("1.5", "positive integer")])
def test_bad_pixel_scale_names_the_field(value, message):
    with pytest.raises(ConfigError, match=rf"pixel_scale.reference_width_px.*{message}"):
        load_pipeline("default", [f"pixel_scale.reference_width_px={value}"])
    with pytest.raises(ConfigError, match="only reference_width_px"):
        load_pipeline("default", ["pixel_scale.width=320"])
