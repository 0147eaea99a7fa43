"""Fixtures for tests/calib; the rig builders live in rigs.py."""

from __future__ import annotations

import pytest

from flowkit.calib import StereoCalibration, clear_rectification_cache

from .rigs import make_rig


@pytest.fixture
def rig() -> StereoCalibration:
    return make_rig()


@pytest.fixture(autouse=True)
def _fresh_rectification_cache():
    clear_rectification_cache()
    yield
    clear_rectification_cache()
