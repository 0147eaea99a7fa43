"""LeRobot's own viewer, ``lerobot-dataset-viz``, on a flowkit dataset (saved to an .rrd, no viewer)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from flowkit.dataset import keys
from tests.dataset.conftest import REPO_ID

BIN = Path(sys.executable).parent


def lerobot_env(tmp_path: Path) -> dict[str, str]:
    """Environment for a LeRobot CLI run: hub offline, its caches under ``tmp_path`` (not the home folder)."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp_path / "hf-datasets"),
            "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home"), "WANDB_MODE": "disabled"}


def test_lerobot_dataset_viz_saves_an_rrd(kinematic_dataset, tmp_path):
    out = tmp_path / "rrd"
    cmd = [str(BIN / "lerobot-dataset-viz"), "--repo-id", REPO_ID, "--root", str(kinematic_dataset),
           "--episode-index", "1", "--save", "1", "--output-dir", str(out), "--num-workers", "0",
           "--batch-size", "4"]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, env=lerobot_env(tmp_path), timeout=300)
    if proc.returncode != 0 and "libtorchcodec" in proc.stderr:
        pytest.fail(
            "lerobot-dataset-viz picked torchcodec, which is installed but cannot decode here (it needs FFmpeg's "
            "shared libraries and the torchcodec release of the installed torch); rerun scripts/setup.sh "
            "(`make install`), which removes such a torchcodec so LeRobot reads videos with pyav.\n"
            + proc.stderr[-2000:]
        )
    assert proc.returncode == 0, proc.stderr[-4000:]
    rrd = out / f"{REPO_ID.replace('/', '_')}_episode_1.rrd"
    assert rrd.is_file(), sorted(p.name for p in out.glob("*"))
    import rerun as rr

    # LeRobot logged both stereo cameras and, from observation.state/action, one scalar per named dimension
    entities = {c.entity_path for c in rr.dataframe.load_recording(str(rrd)).schema().component_columns()}
    assert {f"/{keys.IMAGE_LEFT}", f"/{keys.IMAGE_RIGHT}"} <= entities
    assert {f"/state/{i}" for i in range(16)} | {f"/action/{i}" for i in range(16)} <= entities
