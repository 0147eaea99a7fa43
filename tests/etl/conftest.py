"""Fixtures for runner tests: small synthetic stereo episodes with known disparity."""

from __future__ import annotations

from pathlib import Path

import pytest

from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

SMALL = SyntheticStereoSpec(width=128, height=96, num_frames=6, fx_px=110.0, disparity_px=10.0)


@pytest.fixture
def episodes(tmp_path: Path) -> Path:
    """A folder of two frame-folder episodes."""
    root = tmp_path / "videos"
    write_frame_dir_episode(root / "ep_a", SMALL)
    write_frame_dir_episode(root / "ep_b", SyntheticStereoSpec(**{**SMALL.__dict__, "seed": 3, "num_frames": 4}))
    return root


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), skipping the lock and run-level files."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name not in (".lock",):
            out[str(p.relative_to(root))] = p.read_bytes()
    return out
