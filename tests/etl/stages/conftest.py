"""Fixtures for tests/etl/stages; the synthetic scene and rig builders live in synth.py."""

from __future__ import annotations

import pytest

from flowkit.calib.rectify import clear_rectification_cache


@pytest.fixture(autouse=True)
def _fresh_rectification_cache():
    clear_rectification_cache()
    yield
    clear_rectification_cache()
