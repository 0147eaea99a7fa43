"""The schema file and the features built from keys.py describe the same dataset."""

from __future__ import annotations

import pytest

from flowkit.dataset import keys
from flowkit.dataset.features import DatasetLayout, build_features, expected_features
from flowkit.errors import ConfigError


@pytest.mark.parametrize("n_arms", [None, 2])
def test_schema_matches_build_features(n_arms):
    layout = DatasetLayout(K=8, N=32, H=4, n_tools=2, image_hw=(48, 64), n_arms=n_arms)
    built = build_features(layout)
    expected = expected_features(layout)
    assert set(built) == set(expected)
    for key, spec in expected.items():
        assert built[key]["dtype"] == spec["dtype"], key
        assert tuple(built[key]["shape"]) == spec["shape"], key
    assert (keys.STATE in built) == (n_arms is not None)
    assert built[keys.STATE if n_arms else keys.CONTACT]["shape"] == ((16,) if n_arms else (8,))
    assert expected[keys.POINTCLOUD_COUNT]["range"] == (0, 32)  # symbolic "N" resolved


def test_layout_validation_names_the_field():
    with pytest.raises(ConfigError, match="DatasetLayout.K"):
        DatasetLayout(K=0, N=32, H=4, n_tools=1, image_hw=(48, 64))
    with pytest.raises(ConfigError, match="image_hw"):
        DatasetLayout(K=8, N=32, H=4, n_tools=1, image_hw=(48,))
    layout = DatasetLayout(K=8, N=32, H=4, n_tools=1, image_hw=(48, 64), n_arms=1)
    assert DatasetLayout.from_json(layout.to_json()) == layout
